"""The console's views on viser: the sonar fan, the 3D scene, the plots, the status bar and the
controls. Each module draws from a :class:`console.session.Snapshot`; none of them steps the
vehicle or the Autonomy."""
