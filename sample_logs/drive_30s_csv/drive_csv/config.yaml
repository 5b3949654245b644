# made by roamcal 0.1.0 simulate: duration 30 s, seed 2
# reads the CSV files of this folder
datum: {lat: 45.47, lon: 9.23, alt: 120.0}
keyframe_rate: 10.0
sensors:
  imu:
    kind: imu
    file: imu.csv
    columns: {t: t_ns, gyro_x: gyro_x, gyro_y: gyro_y, gyro_z: gyro_z, accel_x: accel_x, accel_y: accel_y,
      accel_z: accel_z, var_gyro_x: var_gyro_x, var_gyro_y: var_gyro_y, var_gyro_z: var_gyro_z, var_accel_x: var_accel_x,
      var_accel_y: var_accel_y, var_accel_z: var_accel_z}
    units: {t: ns}
    position: [0.96, -0.03, 0.9]
    rotation_rpy: [3.141592653589793, 0.0, 1.5707963267948966]
    noise: {gyro: 0.0002, accel: 0.002, gyro_bias_walk: 1.0e-06, accel_bias_walk: 1.0e-05}
    params:
      gyro_bias: [0.004399729392, -0.002696956863, 0.002196096329]
      accel_bias: [0.04505256484, -0.08801192823, 0.02706138757]
    estimate: [gyro_bias, accel_bias]
  gnss:
    kind: gnss
    file: gnss.csv
    columns: {t: t_ns, lat: lat, lon: lon, alt: alt, status: status, var_e: var_e, var_n: var_n, var_u: var_u}
    units: {t: ns}
    position: [0.77, -0.414, 0.968]
    noise: {position: 0.3, vertical: 0.45}
    params:
      lever_arm: [0.77, -0.414, 0.968]
      time_offset: 0.0
    estimate: [lever_arm, time_offset]
  mag:
    kind: magnetometer
    file: mag.csv
    columns: {t: t_ns, mag_x: mag_x, mag_y: mag_y, mag_z: mag_z, var_mag_x: var_mag_x, var_mag_y: var_mag_y,
      var_mag_z: var_mag_z}
    units: {t: ns, mag: T}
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
    file: wheels.csv
    columns: {t: t_ns, speed: speed, steer: steer}
    units: {t: ns}
    noise: {speed: 0.02, yaw_rate: 0.0144}
    params: {k_speed: 0.06424, k_steer: -0.50598, steer_offset: -0.0066, time_offset: 0.0, wheelbase: 1.25}
    estimate: [k_speed, k_steer, steer_offset, time_offset]
