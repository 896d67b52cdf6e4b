# Suite scenario "corridor_snake": the corridor and timing of corridor_straight, wiggling
# 0.70 m either side of the axis (5 periods per leg, wavelength 4 m; 45.5 m of path).
# Landmarks seen per tick (seed 0): mean 32.8, 23..37; documented band: 20 to 45.
# The map layout is fixed by landmarks.seed; the study's seeds vary the measurement noise only.
# Suite name "corridor_snake" in bcmhe_ros.eval.suite; any path loads with sim_ros.load_scenario.
name: corridor_snake     # scenario name (the file's stem)
seed: 0                  # measurement-noise seed (numpy PCG64); study run i uses seed i
t0_ns: 0                 # t_0 [ns]; stamps t_{k,i} = t0 + k dt_vis + i dt_odo
dt_odo: 0.01             # odometry period Delta_odo [s] (not given in the paper)
dt_vis: 0.1              # visual period Delta_vis [s] = m dt_odo, m integer (not given; m = 10)
duration: 166.0          # simulated time [s]: 2 legs of 80 + 1 s, one 4 s turn -> n_ticks = 1660
fine_substeps: 20        # RK4 sub-steps of the true trajectory per odometry step
noise_scale: 1.0         # multiplies every noise std dev; 0.0 gives noise-free data
bearing_range: 3.6       # bearing sensor range [m] (paper: 3.6 m for the corridor scenarios)
robot:                   # eq:diff_drive geometry (paper values)
  D: 0.043               # wheel separation [m] (paper: 0.043; a real Jackal is ~0.43)
  R_r: 0.1               # right wheel radius [m] (paper: 0.1)
  R_l: 0.1               # left wheel radius [m] (paper: 0.1)
R_vis: 0.001             # bearing noise covariance, scalar * I2 [-] (paper: 0.001 I)
Q_in: 1.0e-5             # inertial increment covariance, scalar * I3 [m^2, rad^2]
                         # (paper: 1e-4 dt_vis I3 = 1e-5 I3 at dt_vis 0.1; re-set with dt_vis)
Q_odo: 0.009             # wheel-speed noise covariance, scalar * I2 [rad^2/s^2] (paper: 0.009 I2)
trajectory:
  kind: snake            # circle | straight | snake
  leg_length: 20.0       # one leg from x = 0 to x = 20 on the corridor axis [m]
  legs: 2                # 2 legs = out and back, one turn in place by pi between them
  speed: 0.25            # cruise speed of progress along the axis [m/s]
  accel_time: 1.0        # raised-cosine acceleration and braking time per leg [s]
  turn_time: 4.0         # duration of the turn in place by pi [s]
  wiggle_amplitude: 0.71 # A [m] of y = A sin(2 pi n s/L) sin(pi s/L); peak lateral offset 0.70 m
  wiggle_periods: 5      # n, full wiggle periods per leg (wavelength 4 m)
landmarks:
  layout: corridor       # double_ring | corridor
  count: 120             # J, number of landmarks (paper: 100), half on each side
  seed: 0                # seed of the map layout (fixed: every noise seed sees the same map)
  side_min: 1.5          # landmarks at |y| >= 1.5 [m]
  side_max: 1.8          # landmarks at |y| <= 1.8 [m]
  x_margin: 1.0          # landmarks span x in [-1, 21] [m]
