# true calibration, made by roamcal 0.1.0 simulate: duration 90 s, seed 1
sensors:
  imu:
    gyro_bias:
      value: [0.0040090517280939875, -0.0030085053553316607, 0.0019986376923021767]
      sigma: 0.0
      unit: rad/s
    accel_bias:
      value: [0.04983248476571889, -0.07990571467052295, 0.02995460513945399]
      sigma: 0.0
      unit: m/s^2
    rotation_rpy:
      value: [3.141592653589793, 0.0, 1.5707963267948966]
      sigma: 0.0
      unit: rad
  gnss:
    lever_arm:
      value: [0.7, -0.46, 0.88]
      sigma: 0.0
      unit: m
    time_offset: {value: 0.1, sigma: 0.0, unit: s}
  mag:
    hard_iron:
      value: [3.0e-06, -2.0e-06, 1.5e-06]
      sigma: 0.0
      unit: T
    soft_iron:
      value:
      - [1.02, 0.03, -0.02]
      - [0.03, 0.97, 0.04]
      - [-0.02, 0.04, 1.01]
      sigma: 0.0
      unit: '1'
    field:
      value: [0.0, 2.2e-05, -4.0e-05]
      sigma: 0.0
      unit: T
  wheels:
    k_speed: {value: 0.0584, sigma: 0.0, unit: m/s per raw unit}
    k_steer: {value: -0.5622, sigma: 0.0, unit: rad per raw unit}
    steer_offset: {value: -0.006, sigma: 0.0, unit: rad}
    wheelbase: {value: 1.25, sigma: 0.0, unit: m}
    time_offset: {value: 0.03, sigma: 0.0, unit: s}
  diff:
    wheel_radius_left: {value: 0.165, sigma: 0.0, unit: m}
    wheel_radius_right: {value: 0.167, sigma: 0.0, unit: m}
    track_width: {value: 0.55, sigma: 0.0, unit: m}
    time_offset: {value: 0.03, sigma: 0.0, unit: s}
datum: {lat: 45.47, lon: 9.23, alt: 120.0}
units: {mag: T}
simulation:
  roamcal: 0.1.0
  duration_s: 90.0
  seed: 1
  diff_drive: true
  gnss_outage_s: [50.0, 65.0]
  gnss_sigma_m: 0.3
  gnss_outliers: 0
  gnss_outlier_m: 1000.0
  gnss_lag_s: 0.1
  wheel_lag_s: 0.03
  still_s: 5.0
  stop_every_s: 150.0
  stop_s: 3.0
  terrain_scale: 1.0
  bump_scale: 1.0
  axle_height_m: 0.3
  start_time_ns: 1700000000000000000
  imu_rate_hz: 100.0
  gnss_rate_hz: 5.0
  mag_rate_hz: 50.0
  wheels_rate_hz: 50.0
  diff_rate_hz: 50.0
  truth_rate_hz: 20.0
  truth_init: false
  init_error: 0.1
  noiseless: false
  mag_rotation_rpy: null
  k_speed: 0.0584
  k_steer: -0.5622
  steer_offset: -0.006
  wheelbase: 1.25
  wheel_radius_left: 0.165
  wheel_radius_right: 0.167
  track_width: 0.55
  gyro_noise: 0.0002
  accel_noise: 0.002
  gyro_bias_walk: 1.0e-06
  accel_bias_walk: 1.0e-05
  mag_noise_t: 1.0e-07
  speed_noise: 0.02
  steer_noise: 0.002
  wheel_rate_noise: 0.02
  late_start_s: {gnss: 1.2, mag: 0.4, wheels: 0.25, diff: 0.25}
  early_stop_s: {gnss: 0.7, mag: 0.9, wheels: 0.15, diff: 0.15}
  messages: {imu: 9000, gnss: 366, mag: 4435, wheels: 4480, diff: 4480}
  note: gyro_bias and accel_bias are the time means of the drifting biases; truth.csv holds their series
    (bg_*, ba_*)
