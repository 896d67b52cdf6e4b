"""MCAP bags in rosbag2's conventions: writing, reading, record, replay, run_bag, scoring."""
