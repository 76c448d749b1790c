"""The vehicle: the quadrotor's MuJoCo model (airframe) and its cascaded flight control."""
