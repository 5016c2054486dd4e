# Dobot CR5 (5 kg payload, reach ~0.9 m). Kinematics: the vendor URDF's joint origins
# (parent -> joint frame), each joint a revolute about its local z. SI units.
model: dobot_cr5
vendor: Dobot
kinematics:
  joints:
    - {xyz: [0.0, 0.0, 0.147], rpy: [0.0, 0.0, 0.0]}
    - {xyz: [0.0, 0.0, 0.0], rpy: [1.5707963267948966, 1.5707963267948966, 0.0]}
    - {xyz: [-0.427, -0.00035, 0.0], rpy: [0.0, 0.0, 0.0]}
    - {xyz: [-0.357, 0.00035, 0.141], rpy: [0.0, 0.0, -1.5707963267948966]}
    - {xyz: [0.0, -0.116, 0.0], rpy: [1.5707963267948966, 0.0, 0.0]}
    - {xyz: [0.0, 0.105, 0.0], rpy: [-1.5707963267948966, 0.0, 0.0]}
  tcp: {xyz: [0.0, 0.0, 0.16], rpy: [0.0, 0.0, 0.0]}  # flange -> gripper TCP (between pads)
limits:
  position_lower: [-6.28, -6.28, -2.792, -6.28, -6.28, -6.28]
  position_upper: [6.28, 6.28, 2.792, 6.28, 6.28, 6.28]
  # The vendor URDF gives no velocity limits. The CR5 datasheet quotes 180 deg/s on all
  # joints; we plan at 2/3 of that (2.09 rad/s) to stay clear of the collaborative
  # speed monitor.
  velocity: [2.09, 2.09, 2.09, 2.09, 2.09, 2.09]
  acceleration: [4.0, 4.0, 4.0, 6.0, 6.0, 6.0]
  jerk: [30.0, 30.0, 30.0, 60.0, 60.0, 60.0]
# Home: TCP at (0.30, -0.20, 0.40) m, tool z straight down, tool x along base x (yaw 0);
# inside the workspace box, off the camera's view of the pick area, elbow up.
home: [2.151803, -0.295423, 1.555758, 0.310462, -1.570796, -2.560586]
# Link capsules (RobotModel.link_capsules; the camera twin renders them, motion.visibility
# checks them against the camera's view of the pick area). Link i runs from frame i (0:
# the base) to joint i + 1, its tube offset_m along joint i's axis; radius_m covers the
# joint housings at its ends. The upper-arm and forearm offsets are the lateral
# positions of those links' centres of mass in the vendor URDF (dobot_description cr5:
# Link2 z 0.1425 m, Link3 z 0.0227 m): the tubes sit beside the kinematic chain, as on
# the real arm. ASSUMPTION (no drawing at hand): joint modules about 0.13 m across at the
# shoulder and elbow, 0.09 m at the wrist; the base 0.16 m.
# Gripper (Robotiq 2F-85, configs/grippers/robotiq_2f85.yaml): body from the flange to
# the palm's underside (TCP 0.16 + pad 0.038 / 2 - finger length 0.06 = 0.119 m), radius
# the half diagonal of its 0.10 x 0.075 m footprint; a finger either side, its axis with
# the jaws fully open (0.085 / 2 + 0.008 / 2 m pad), radius the half diagonal of the
# 0.008 x 0.022 m pad (rounded up), to the pad's bottom (0.038 / 2 m past the TCP).
geometry:
  links:
    - {radius_m: 0.08}                   # base -> joint 1
    - {radius_m: 0.07}                   # joint 1 -> 2 (zero length: the shoulder)
    - {radius_m: 0.065, offset_m: 0.1425}  # upper arm
    - {radius_m: 0.055, offset_m: 0.0227}  # forearm (the wrist-1 housing at its end)
    - {radius_m: 0.045}                  # wrist 1 -> 2
    - {radius_m: 0.045}                  # wrist 2 -> 3 (the flange)
  tool: {radius_m: 0.063, length_m: 0.119, fingers_radius_m: 0.013,
         fingers_spread_m: 0.0465, fingers_reach_m: 0.02}
driver_defaults:  # hal/arms/dobot.py (TCP/IP protocol V4)
  host: 192.168.5.1
  port: 29999  # dashboard
  feedback_port: 30004  # 8 ms feedback packets
  timeout_s: 2.0  # per dashboard command
