"""The emulated ROV: the simulator behind ArduSub's MAVLink and the Oculus network protocol."""
