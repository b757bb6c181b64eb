"""The robot as the daemon sees it: segments, calibration, health, odometry, the step executor."""
