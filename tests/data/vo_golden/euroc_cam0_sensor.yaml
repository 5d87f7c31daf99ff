# General sensor definitions.
sensor_type: camera
comment: bslam rendered camera (ideal pinhole, no distortion)

# Sensor extrinsics wrt. the body-frame (the IMU; without an IMU, cam0).
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 25.0
resolution: [8, 6]
camera_model: pinhole
intrinsics: [10.0, 12.0, 3.5, 2.5] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [0.0, 0.0, 0.0, 0.0]
