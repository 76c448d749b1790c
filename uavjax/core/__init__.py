"""Core: config trees, rotations, geometry and constants; imports nothing else of uavjax."""
