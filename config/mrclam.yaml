# Estimator settings for the UTIAS MRCLAM robots (README "Real data: UTIAS MRCLAM"), on top of
# the defaults; the robot geometry, clocks and known initial pose come from the imported bag's
# metadata (bcmhe_ros.bag.import_mrclam), so run_bag needs only this file:
#   .venv/bin/python -m bcmhe_ros.bag.run_bag runs/mrclam6_r3.mcap --params-file config/mrclam.yaml
# r_vis and q_odo: `python -m bcmhe_ros.eval.mrclam calibrate runs/mrclam6_r3.mcap` (estimated
# against robot 3's GROUND TRUTH: calibration only), rounded, on a bag imported with the
# importer's default --command-delay 0.2 (the commands act ~0.2 s after they are logged).
bcmhe_estimator:
  ros__parameters:
    motion_links: "wheels"             # no inertial sensor: the wheel-odometry link alone
    r_vis: [8.5e-05, 8.5e-05]          # bearing angle std-dev ~0.0092 rad (28 of 4342 gross outliers left out)
    q_odo: [1.6, 1.3]                  # [(rad/s)^2] on the commanded wheel speeds (R = 0.036 m): ~0.04 m/s ([3.7, 3.6] without the command delay)
    bearing_max_angle: 0.6             # the camera's field of view is about +-0.55 rad
    landmark_init_depth: 3.0           # [m] landmarks are seen from 0.9 to 8.6 m
    landmark_init_sigma_along: 2.0     # [m] wide along the first ray (depth unobserved)
    landmark_init_range_sigma: 0.05    # the camera's ranges place new landmarks (calibrate: robust std-dev 2.0-5.4 % over the 5 robots)
    prior_gate: 200.0                  # robust arrival cost, acting on gross disagreements only: 0.23 / 0.26 / 0.07 / 0.30 / 0.35x DR; 25 (the default) gave 0.30 / 0.28 / 0.07 / 0.27 / 0.38x, none 0.22 / 0.26 / 0.08 / 0.34 / 0.53x (README)
    arrival_frame: "map"               # the linear conditionals: the anchor frame (the default) gave 0.41 / 0.30 / 0.07 / 0.27 / 0.43x (README)
    conditional_inflation: 2.0         # the previous defaults: the suite's 1.5 with reentry_inflation 3 gave 0.59 / 0.28 / 0.08 / 0.31 / 0.34x (README)
    reentry_inflation: 1.0
    visualization_period: 1.0          # [s] bcmhe/path + landmarks at most once a second (run_bag: stamp time; the path is republished whole)
