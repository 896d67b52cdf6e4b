# Parameters of the BCD-MHE estimator node (bcmhe_ros/ros/estimator_node.py), node name
# bcmhe_estimator. Every key of EstimatorSettings (bcmhe_ros/core/settings.py) is a read-only
# parameter of the same name and type, read once at start-up; a bad value stops the node.
# ROS 2 parameters are statically typed: floats need a decimal point (1.0, not 1) and float
# lists need float entries ([0.0, 0.0, 0.0]).
#   ros2 run bcmhe_ros estimator_node --ros-args --params-file config/estimator.yaml
# Values below are the defaults (profile 'anchored'); robot, clocks and noise match the
# "circle" scenario (config/circle.yaml) and the paper, section VI.
bcmhe_estimator:
  ros__parameters:
    method: "anchored"                 # 'anchored' (default, README "The method") | 'bcd' (Algorithm 1 as written) | 'batch' (batch MHE P_k,ba)
    # -- robot, eq:diff_drive ---------------------------------------------------------------
    wheel_separation: 0.043            # D [m]; paper 0.043 (a real Jackal is ~0.43)
    wheel_radius_right: 0.1            # R_r [m]; paper 0.1
    wheel_radius_left: 0.1             # R_l [m]; paper 0.1
    # -- clocks -----------------------------------------------------------------------------
    dt_odo: 0.01                       # Delta_odo [s], odometry period (not in the paper; our choice)
    dt_vis: 0.1                        # Delta_vis [s] = m * dt_odo, m integer (not in the paper; m = 10)
    # -- noise (paper section VI), diagonals --------------------------------------------------
    r_vis: [0.001, 0.001]              # diag(R_vis), bearing component variance [-]; paper 0.001 I2
    q_in: [1.0e-5, 1.0e-5, 1.0e-5]     # diag(Q_in) [m^2, m^2, rad^2]; paper 1e-4 dt_vis I3
    q_odo: [0.009, 0.009]              # diag(Q_odo) [(rad/s)^2]; paper 0.009 I2
    # -- MHE --------------------------------------------------------------------------------
    horizon: 20                        # N, visual periods in the window (N+1 states); our choice
    motion_links: "inertial+wheels"    # 'inertial' (paper) | 'wheels' | 'inertial+wheels'; 'bcd' needs 'inertial'
    max_landmark_step: 1.0             # largest landmark move of one iteration [m]; our choice
    # -- anchored ---------------------------------------------------------------------------
    window_iterations: 2               # Gauss-Newton iterations of the window problem per tick (anchored, batch)
    window_tolerance: 0.001            # stop the iterations once a step's predicted cost decrease is below this (anchored)
    reentry_inflation: 3.0             # >= 1, on top of conditional_inflation, on the conditional of a landmark seen again after leaving the window
    reentry_drift: "shared"            # 'shared' (every re-entering landmark's old anchor displaced alike) | 'rigid' (the old map turns about the anchors' centroid)
    reentry_drift_gap: 0               # [visual ticks] old anchors further apart get separate drifts (at most 4); 0 = one drift
    bearing_gate: 0.0                  # Mahalanobis gate (2 dof) on bearings of known landmarks; 0.0 = off
    conditional_inflation: 1.5         # >= 1, on each landmark's conditional given the newest pose (README)
    arrival_frame: "anchor"            # 'anchor' (conditionals move with their anchor pose) | 'map' (linear, earlier rounds)
    prior_gate: 25.0                   # robust arrival cost: chi-square above which a conditional is down-weighted; 0.0 = off
    inflation_landmarks: 40.0          # above this many window landmarks beta grows by sqrt(L / 40); 0.0 = fixed beta
    # -- bcd (the paper's Algorithm 1) --------------------------------------------------------
    landmark_iterations: 3             # Gauss-Newton iterations of each (P_k,l,j) per tick; our choice
    state_iterations: 2                # Gauss-Newton iterations of (P_k,z) per tick; our choice
    bcd_sweeps: 1                      # block-coordinate sweeps per tick (landmarks, then state); paper 1
    window_states: "filtered"          # 'filtered' (Algorithm 1 as written) | 'smoothed' (variant)
    state_bearing_weight: "paper"      # 'paper' = R_vis^-1 | 'landmark_inflated' (variant)
    state_landmark_min_age: 0          # ticks a landmark is tracked before its bearings enter (P_k,z);
                                       # 0 = at once (paper); > 0 is a parallax gate
    arrival_state_correction: true     # correct Pi_zz with the bearings in the arrival-cost EKF (paper);
                                       # false keeps the predicted Pi+_zz
    # -- measurement input ------------------------------------------------------------------
    bearing_max_angle: 3.141592653589793  # FOV gate [rad] off the body x axis, in (0, pi]; pi = no gate
    bearing_offset: 0.0                # [rad] the camera's yaw in the body frame (bearings rotated by it, after the FOV gate)
    bearing_norm_min: 0.5              # bearing points shorter than this are dropped (points_bad_norm)
    bearing_norm_max: 1.5              # ... and longer than this (> bearing_norm_min); a bearing is ~unit
    time_jump: 10.0                    # [s] forward jump held as suspect: glitch dropped or restart (0.0 = off)
    reset_on_backward_jump: false      # a backward jump beyond time_jump restarts instead of being rejected
    max_speed: 20.0                    # [m/s] faster wheel rims / inertial increments are rejected as implausible (0.0 = off)
    max_turn_rate: 60.0                # [rad/s] ... and faster turning, by the wheels or the increments (0.0 = off)
    max_frame_points: 1000             # most points of one bearing frame used; excess dropped (points_over_cap)
    # -- initialisation ---------------------------------------------------------------------
    initial_pose: [0.0, 0.0, 0.0]      # z_0 [m, m, rad]: the known initial pose = map origin
    initial_pose_variance: [1.0e-6, 1.0e-6, 1.0e-6]  # diag(Pi_zz,0); tiny but > 0 (known pose)
    landmark_init_depth: 1.9           # depth of a new landmark along its first ray [m]; our choice,
                                       # ~0.95 x bearing range (circle: 2 m)
    landmark_init_sigma_along: 0.5     # std-dev along the first ray [m]; ~0.25 x range (depth unobserved)
    landmark_init_range_sigma: 0.0     # > 0: a new landmark at its measured range (bearings' 'range' field), std-dev this x range
    landmark_init_sigma_across: 0.1    # std-dev across the first ray [m], before that ray is fused
    # -- execution --------------------------------------------------------------------------
    workers: 1                         # landmark-subproblem threads; results identical for any count
    chunk_size: 256                    # bcd: most landmarks per compiled call: one of 8, 16, 32, 64, 128, 256
    blas_threads: 1                    # BLAS/LAPACK threads (process-wide); 0 = leave alone
    compile_functions: true            # compile CasADi functions to C (cached in ~/.cache/bcmhe_ros)
    # -- node -------------------------------------------------------------------------------
    map_frame: "map"                   # frame of the estimates (REP-105)
    base_frame: "base_link"            # frame expected on wheel_speeds and bearings (REP-103)
    path_max_length: 0                 # poses kept in bcmhe/path; 0 = all
    ellipse_sigma: 2.0                 # k of the k-sigma landmark ellipses; 2.0 holds 86.5% in 2D
    visualization_period: 0.0          # [s, wall; run_bag: stamp] 0.0 = path/markers after every tick; T = at most every T s
    visualization_budget: 0.2          # (0, 1] fraction of wall time path/markers may take when the node is behind
    diagnostics_period: 1.0            # [s, wall] period of /diagnostics (also sent at shutdown)
    stall_timeout: 2.0                 # [s, wall] give up on missing data after this long; 0.0 = never
    use_sim_time: false                # true when fed by sim_node (/clock) or a bag replay
