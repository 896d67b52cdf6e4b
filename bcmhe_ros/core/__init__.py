"""The estimator, ROS-free: models (section II), subproblems (section IV), arrival cost,
Algorithm 1 and the tick assembler. Nothing here imports rclpy or a message package."""
