# Scenario "snake" of Flayac & Shames, section VI: the corridor of "straight", same legs, turns
# and timing, but wiggling around the axis. Loaded by sim_ros.load_scenario("snake").
name: snake
seed: 0                  # measurement-noise seed (numpy PCG64); Monte Carlo run i uses seed i
t0_ns: 0                 # t_0 [ns]; stamps t_{k,i} = t0 + k dt_vis + i dt_odo
dt_odo: 0.01             # odometry period Delta_odo [s] (not given in the paper)
dt_vis: 0.1              # visual period Delta_vis [s] = m dt_odo, m integer (not given; m = 10)
duration: 84.0           # simulated time [s]: 4 legs of 18 s + 3 turns of 4 s -> n_ticks = 840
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
  leg_length: 8.0        # one leg from x = 0 to x = 8 on the corridor axis [m]
  legs: 4                # 4 legs = 2 round trips, a turn in place by pi between legs
  speed: 0.5             # cruise speed of progress along the axis [m/s] (path speed <= 0.64)
  accel_time: 2.0        # raised-cosine acceleration and braking time per leg [s]
  turn_time: 4.0         # duration of each turn in place by pi [s] (peak yaw rate pi/2 rad/s)
  wiggle_amplitude: 0.5  # A [m] of y = A sin(2 pi n s/L) sin(pi s/L); peak lateral offset 0.46 m
  wiggle_periods: 2      # n, full wiggle periods per leg (wavelength 4 m)
landmarks:
  layout: corridor       # double_ring | corridor
  count: 100             # J, number of landmarks (paper: 100), half on each side
  seed: 0                # seed of the map layout (kept fixed across Monte Carlo runs)
  side_min: 1.2          # landmarks at |y| >= 1.2 [m]
  side_max: 1.8          # landmarks at |y| <= 1.8 [m]
  x_margin: 1.0          # landmarks span x in [-1, 9] [m]
