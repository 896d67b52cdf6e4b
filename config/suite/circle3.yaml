# Suite scenario "circle3": 3 loops of a radius-3 m circle (180 s, 56.5 m of path), landmarks
# in a double ring 1 m inside and outside it. Longer and wider than the paper's circle: the map
# is closed once per loop, three times.
# Landmarks seen per tick (seed 0): mean 19.5, 19..21; documented band: 10 to 30.
# The map layout is fixed by landmarks.seed; the study's seeds vary the measurement noise only.
# Suite name "circle3" in bcmhe_ros.eval.suite; any path loads with sim_ros.load_scenario.
name: circle3            # scenario name (the file's stem)
seed: 0                  # measurement-noise seed (numpy PCG64); study run i uses seed i
t0_ns: 0                 # t_0 [ns]; stamps t_{k,i} = t0 + k dt_vis + i dt_odo
dt_odo: 0.01             # odometry period Delta_odo [s] (not given in the paper)
dt_vis: 0.1              # visual period Delta_vis [s] = m dt_odo, m integer (not given; m = 10)
duration: 180.0          # simulated time [s]: 0.5 s ramp + 3 loops of 59.84 s -> n_ticks = 1800
fine_substeps: 20        # RK4 sub-steps of the true trajectory per odometry step
noise_scale: 1.0         # multiplies every noise std dev; 0.0 gives noise-free data
bearing_range: 2.0       # bearing sensor range [m] (paper: 2 m for the circle)
robot:                   # eq:diff_drive geometry (paper values)
  D: 0.043               # wheel separation [m] (paper: 0.043; a real Jackal is ~0.43)
  R_r: 0.1               # right wheel radius [m] (paper: 0.1)
  R_l: 0.1               # left wheel radius [m] (paper: 0.1)
R_vis: 0.001             # bearing noise covariance, scalar * I2 [-] (paper: 0.001 I)
Q_in: 1.0e-5             # inertial increment covariance, scalar * I3 [m^2, rad^2]
                         # (paper: 1e-4 dt_vis I3 = 1e-5 I3 at dt_vis 0.1; re-set with dt_vis)
Q_odo: 0.009             # wheel-speed noise covariance, scalar * I2 [rad^2/s^2] (paper: 0.009 I2)
trajectory:
  kind: circle           # circle | straight | snake
  radius: 3.0            # circle radius [m]; starts at the origin heading +x, centre (0, 3)
  speed: 0.315           # cruise speed [m/s] (yaw rate 0.105 rad/s, 59.8 s per loop)
  accel_time: 1.0        # smooth raised-cosine speed ramp from rest [s]
landmarks:
  layout: double_ring    # double_ring | corridor
  count: 100             # J, number of landmarks (paper: 100)
  seed: 0                # seed of the map layout (fixed: every noise seed sees the same map)
  ring_offset: 1.0       # ring radii radius -/+ 1.0 = 2.0 m and 4.0 m [m]
  radial_jitter: 0.05    # uniform radial jitter +/- [m]
