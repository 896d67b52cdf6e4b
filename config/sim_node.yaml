# Parameters of the simulator node (sim_ros/sim_node.py), node name bcmhe_sim.
# The scenario itself (clocks, robot, noise, trajectory, landmarks) is a scenario YAML such
# as config/circle.yaml; these keys only choose and pace it. Statically typed: floats need
# a decimal point.
#   ros2 run bcmhe_ros sim_node --ros-args --params-file config/sim_node.yaml
bcmhe_sim:
  ros__parameters:
    scenario: "circle"                 # 'circle' | 'straight' | 'snake' (in config/) or a YAML path
    seed: -1                           # measurement-noise seed; -1 = the scenario YAML's seed
    duration: 0.0                      # simulated time [s]; 0.0 = the scenario YAML's duration
    rate: 1.0                          # 1.0 = real time, r = r x real time, 0.0 = as fast as possible
    wait_for_subscribers: 1            # publish once this many subscribers (1: the estimator)
                                       # matched on each measurement topic; 0 = do not wait
    wait_timeout: 30.0                 # ... or after this long [s, wall]; 0.0 = wait forever
    lockstep: false                    # rate 0.0: tick k+1 only after bcmhe/pose of tick k
    lockstep_timeout: 5.0              # lockstep: go on without a tick's pose after this long [s]
    publish_clock: true                # publish /clock (sim time) with the stamps
    publish_ground_truth: true         # publish ground_truth/pose and ground_truth/landmarks
    map_frame: "map"                   # frame of inertial increments and ground truth (REP-105)
    base_frame: "base_link"            # frame of wheel speeds and bearings (REP-103)
    # use_sim_time (every node has it): true makes this node's own clock follow /clock.
