"""ROS-free simulator of the paper's section VI scenarios (circle, straight, snake).

``load_scenario`` reads a commented YAML from ``config/``; ``Simulator(cfg).ticks()`` yields
the wheel speeds, inertial increments and bearings of each visual tick (eq:odo_meas,
eq:inertial_meas_1, eq:bearing) with the ground truth for evaluation. Never imports rclpy.
"""
from sim_ros.scenario import LandmarkConfig, ScenarioConfig, TrajectoryConfig, load_scenario
from sim_ros.simulator import SimTick, Simulator

__all__ = ["LandmarkConfig", "ScenarioConfig", "SimTick", "Simulator", "TrajectoryConfig",
           "load_scenario"]
