# config for the bag/MCAP log(s) of this folder, made by roamcal 0.1.0 simulate: duration 60 s, seed 0
datum: {lat: 45.47, lon: 9.23, alt: 120.0}
keyframe_rate: 10.0
sensors:
  imu:
    kind: imu
    topic: /imu/data
    position: [0.96, -0.03, 0.9]
    rotation_rpy: [3.141592653589793, 0.0, 1.5707963267948966]
    noise: {gyro: 0.0002, accel: 0.002, gyro_bias_walk: 1.0e-06, accel_bias_walk: 1.0e-05}
    params:
      gyro_bias: [0.004403840286, -0.002703870921, 0.002198599003]
      accel_bias: [0.04498778694, -0.0879832143, 0.02699959402]
    estimate: [gyro_bias, accel_bias]
  gnss:
    kind: gnss
    topic: /gnss/fix
    position: [0.77, -0.414, 0.968]
    noise: {position: 0.3, vertical: 0.45}
    params:
      lever_arm: [0.77, -0.414, 0.968]
      time_offset: 0.0
    estimate: [lever_arm, time_offset]
  mag:
    kind: magnetometer
    topic: /imu/mag
    rotation_rpy: [3.141592653589793, 0.0, 1.5707963267948966]
    noise: {mag: 1.0e-07}
    params:
      hard_iron: [3.3e-06, -1.8e-06, 1.65e-06]
      soft_iron:
      - [0.918, 0.033, -0.018]
      - [0.033, 0.873, 0.044]
      - [-0.018, 0.044, 0.909]
      field: [0.0, 2.2e-05, -4.0e-05]
    estimate: [hard_iron, soft_iron]
  wheels:
    kind: ackermann
    topic: /quadrivio/odometry
    fields: {speed: speed, steer: steer}
    noise: {speed: 0.02, yaw_rate: 0.0144}
    params: {k_speed: 0.06424, k_steer: -0.50598, steer_offset: -0.0066, time_offset: 0.0, wheelbase: 1.25}
    estimate: [k_speed, k_steer, steer_offset, time_offset]
