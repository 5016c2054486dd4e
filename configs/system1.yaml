# System I of the paper: Elite EC66 + AiNSTEC PRO L 200, eye-to-hand.
# Device models resolve to configs/robots/, configs/cameras/, configs/grippers/.
# `driver:` picks the HAL driver; `cell run --sim` swaps every driver for the twin of the
# same model. All poses are in the robot base frame; metres and radians.
name: "System I: Elite EC66 + AiNSTEC PRO L 200"
robot:
  model: elite_ec66
  driver: elite
  options: {host: 192.168.1.200}
camera:
  model: ainstec_pro_l_200
  driver: ainstec
  options: {serial: ""}
  # Hand-eye calibration (paper eq. 3): p_base = R @ p_cam + T.
  T_base_cam:
    R: [[0.014035, -0.999878, 0.006834], [-0.999847, -0.013962, 0.010568], [-0.010472, -0.006981, -0.999921]]
    T: [0.50, 0.0, 1.00]
gripper:
  model: dh_ag95
  driver: dh_modbus
  options: {port: /dev/ttyUSB0, unit: 1}  # RS-485 adapter; 1 is the AG-95's factory slave id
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
  port: 8765
