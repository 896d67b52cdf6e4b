# Scenario "circle" of Flayac & Shames, section VI: several loops of a circle, landmarks in a
# double ring around its centre. Loaded by sim_ros.load_scenario("circle").
name: circle
seed: 0                  # measurement-noise seed (numpy PCG64); Monte Carlo run i uses seed i
t0_ns: 0                 # t_0 [ns]; stamps t_{k,i} = t0 + k dt_vis + i dt_odo
dt_odo: 0.01             # odometry period Delta_odo [s] (not given in the paper)
dt_vis: 0.1              # visual period Delta_vis [s] = m dt_odo, m integer (not given; m = 10)
duration: 76.0           # simulated time [s]: 0.5 s ramp + 3 loops (75.4 s) -> n_ticks = 760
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
  radius: 2.0            # circle radius [m]; starts at the origin heading +x, centre (0, 2)
  speed: 0.5             # cruise speed [m/s] (yaw rate speed/radius = 0.25 rad/s, 25.1 s per loop)
  accel_time: 1.0        # smooth raised-cosine speed ramp from rest [s]
landmarks:
  layout: double_ring    # double_ring | corridor
  count: 100             # J, number of landmarks (paper: 100)
  seed: 0                # seed of the map layout (kept fixed across Monte Carlo runs)
  ring_offset: 0.7       # ring radii radius -/+ 0.7 = 1.3 m and 2.7 m [m]
  radial_jitter: 0.05    # uniform radial jitter +/- [m]
