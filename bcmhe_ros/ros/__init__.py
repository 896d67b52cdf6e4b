"""The ROS 2 layer: topics, QoS, parameters, message conversions and the estimator node."""
