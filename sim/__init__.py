"""The stand-in for a real ROV: PyBullet world, sonar raycaster, pan-tilt head, vehicle dynamics."""
