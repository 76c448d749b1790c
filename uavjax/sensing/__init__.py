"""Sensors: IMUs and aiding sensors, the laser scanner, and the wall camera."""
