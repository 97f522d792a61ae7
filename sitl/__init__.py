"""A simulated multicopter that speaks MAVLink like ArduPilot and PX4."""
