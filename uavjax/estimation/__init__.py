"""State estimation: complementary filter, Kalman filter, inertial navigation, the estimator."""
