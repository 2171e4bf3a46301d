"""Simulated sensors: terrain, gait and a ray-cast pico flexx with its IMU (see `walk`)."""
