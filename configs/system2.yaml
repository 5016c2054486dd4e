# System II of the paper: Dobot CR5 + Intel RealSense D455, eye-to-hand.
# Device models resolve to configs/robots/, configs/cameras/, configs/grippers/.
# `driver:` picks the HAL driver; `cell run --sim` swaps every driver for the twin of the
# same model. All poses are in the robot base frame; metres and radians.
name: "System II: Dobot CR5 + RealSense D455"
robot:
  model: dobot_cr5
  driver: dobot
  options: {host: 192.168.5.1}
camera:
  model: realsense_d455
  driver: realsense
  options: {serial: ""}
  # Hand-eye calibration (paper eq. 3): p_base = R @ p_cam + T.
  T_base_cam:
    R: [[0.0, -0.906308, -0.422618], [-1.0, 0.0, 0.0], [0.0, 0.422618, -0.906308]]
    T: [0.813, 0.0, 0.725]  # in front of the table, looking back and down at 25 deg
gripper:
  model: robotiq_2f85
  driver: robotiq_modbus
  options: {port: /dev/ttyUSB0, unit: 9}  # RS-485 adapter; 9 is the 2F-85's factory slave id
workspace:  # every TCP target must stay inside this box (base frame)
  min: [0.15, -0.60, -0.01]
  max: [0.75, 0.40, 0.55]
pick_area:  # where perception looks for objects (base frame); keeps the bin and fixtures out
  min: [0.28, -0.26, -0.01]
  max: [0.68, 0.26, 0.30]
place:  # TCP position where a grasped object is released, and the bin it drops into
  xyz: [0.25, -0.42, 0.18]
  yaw_rad: 0.0
  bin_min: [0.115, -0.555, -0.05]  # the bin's inside (280 mm outside, 5 mm walls)
  bin_max: [0.385, -0.285, 0.30]
perception:
  method: cdrgp  # SSGC-Seg + PointGroup geo-clustering split at contacts + ScoreNet‡ (README: Perception)
  checkpoint: ../models/boxes/policy.pt  # trained on AiNSTEC boxes only (models/boxes/MODEL_CARD.md)
  voxel_size_m: 0.005
  n_theta: 60
  alpha: 0.3
  c_theta: 0.5
  d_theta: 2
  height_ref_m: 0.02
  cluster_radius_m: 0.01
  plane_distance_m: 0.004
  veil_angle_deg: 20  # stereo: drop mixed depths at depth edges (README: Veils)
motion:
  approach_height_m: 0.10  # pre-grasp height above the object top
  lift_height_m: 0.15
  linear_speed_m_s: 0.25
cell:
  max_attempts_per_spot: 2
  spot_radius_m: 0.02
  max_cycles: 40
  move_timeout_s: 30.0
sim:
  speed_factor: 25.0
  scenario: 1
  seed: 0
control:  # `cell run` serves the operator screen and API here (`cell status --config ...`)
  host: 127.0.0.1  # another address needs `token:` (or $CDRGP_CONTROL_TOKEN)
  port: 8766
