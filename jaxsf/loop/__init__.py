"""The closed loop: one run of laser, estimator, MPC and plant."""
