# The lab cell: one UR5e with a Robotiq 2F-85 on its flange, a webcam looking at the
# vertical placement plane in profile, a tray on the table. SI units, UR poses
# [x, y, z, rx, ry, rz] with a rotation vector in the robot base frame.
name: lab
robot:
  type: ur_rtde
  host: 192.168.1.102        # controller IP (remote control must be enabled on the pendant)
  frequency: 500.0
gripper:
  type: robotiq
  host: 192.168.1.102        # the URCap's text server runs on the controller
  port: 63352
  force: 20                  # 0-255: food is soft
  speed: 128
camera:
  type: opencv
  device: 0
  width: 640
  height: 480
  fps: 30
calibration:
  camera: calib/camera.yaml  # dlo-cell calibrate camera / register camera
  tray: calib/tray.yaml      # dlo-cell register tray
geometry:
  base_T_tray: [0.45, -0.10, 0.02, 0.0, 0.0, 0.0]   # until `dlo-cell register tray` has run
  tray_size: [0.40, 0.30]
  workspace: [-0.80, -0.80, 0.0, 0.80, 0.80, 0.90]
  gripper: {tcp_depth: 0.0, finger_length: 0.045, finger_width: 0.022, finger_depth: 0.022,
            body_length: 0.15, body_radius: 0.045}
limits:
  tcp_speed: 0.25            # m/s
  tcp_force: 40.0            # N: guards against hitting the tray (food forces are below F/T noise)
  joint_speed_scale: 1.0
  state_timeout: 0.05        # s without a fresh robot state -> link lost
  camera_timeout: 0.5        # s without a camera frame -> camera lost
control:
  rate_hz: 500.0
  lookahead: 0.1
  gain: 300.0
  speed_scale: 0.5
  home_speed: 0.5
  plan_speed: 0.05
  # with the tip on the tray the strip follows the arm's servo lag off the planned path (the first
  # stage II configurations are nearly neutrally stable): stages II/III at half the planned speed
  contact_speed_scale: 0.5
perception:
  models_dir: models
  thresholds: models/thresholds.yaml   # written by `dlo-cell eval-vision`, stamped with the model hash
  max_age: 0.2               # s: older estimates are never acted on
  min_confidence: 0.5
  # nearly straight strips (the touch, the start of stage II): L~ and s0 are not observable,
  # compare shape and tangent only. On 20 nominal campaign sessions (5 019 decided frames) the
  # elastica error's p95 is 2.5-2.8 below k = 0.1, 0.14 at k 0.1-0.15 and <= 0.06 above 0.15
  elastica_min_k: 0.15
  # the segmenter looks at the corridor around the planned shape first, the whole frame when a
  # strip crosses the corridor's border or none is in it (false: always the whole frame)
  segment_window: true
  # the segmenter's graph on ONNX Runtime: int8 (quantized from the shipped fp32 weights, ~1.7x
  # cheaper) or fp32
  segmenter_precision: int8
recovery:
  max_recoveries: 3
  length_tolerance: 0.02
  press_margin: 0.005
  touch_clearance: 0.004
  rest_timeout: 3.0
  stale_limit: 1.0
session:
  flush_s: 1.0
  image_format: jpeg
  jpeg_quality: 90
  state_rate_hz: 50.0
