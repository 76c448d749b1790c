"""Physical constants shared by the physics model, the controller, the sensors and the estimator."""

GRAVITY_MPS2 = 9.81
"""Gravity, m/s^2 (MuJoCo's default); gravity in the world frame is ``(0, 0, -GRAVITY_MPS2)``.

The MJCF world, the controller's hover feed-forward, the accelerometer model and the inertial
navigation all use this one value, so the simulated IMU measures the specific force of the same
gravity the physics applies."""
