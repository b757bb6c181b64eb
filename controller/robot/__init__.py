"""The robot as the daemon sees it: segments and calibration, health, odometry, the step
executor."""
