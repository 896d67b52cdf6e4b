# Estimator settings for the UTIAS MRCLAM robots (README "Real data: UTIAS MRCLAM"), on top of
# the defaults; the robot geometry, clocks and known initial pose come from the imported bag's
# metadata (bcmhe_ros.bag.import_mrclam), so run_bag needs only this file:
#   .venv/bin/python -m bcmhe_ros.bag.run_bag runs/mrclam6_r3.mcap --params-file config/mrclam.yaml
# r_vis and q_odo: `python -m bcmhe_ros.eval.mrclam calibrate runs/mrclam6_r3.mcap` (estimated
# against robot 3's GROUND TRUTH: calibration only), rounded.
bcmhe_estimator:
  ros__parameters:
    motion_links: "wheels"             # no inertial sensor: the wheel-odometry link alone
    r_vis: [9.0e-05, 9.0e-05]          # bearing angle std-dev ~0.0094 rad (29 of 4342 gross outliers left out)
    q_odo: [3.7, 3.6]                  # [(rad/s)^2] on the commanded wheel speeds (R = 0.036 m): ~0.07 m/s
    bearing_max_angle: 0.6             # the camera's field of view is about +-0.55 rad
    landmark_init_depth: 3.0           # [m] landmarks are seen from 0.9 to 8.6 m
    landmark_init_sigma_along: 2.0     # [m] wide along the first ray (depth unobserved)
    landmark_init_range_sigma: 0.05    # the camera's ranges place new landmarks (calibrate: robust std-dev 2.0-5.4 % over the 5 robots)
    prior_gate: 25.0                   # robust arrival cost: shared params 0.30 / 0.16 / 0.06 / 0.52 / 0.29x DR against 0.29 / 0.16 / 0.13 / 0.63 / 0.74x without (README)
    arrival_frame: "map"               # the linear conditionals: the anchor frame (the default) was worse on robots 1, 2 and 5 (README)
    visualization_period: 1.0          # [s] bcmhe/path + landmarks at most once a second (run_bag: stamp time; the path is republished whole)
