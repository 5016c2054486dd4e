# Elite Robots EC66 (6 kg payload, reach ~0.914 m). Kinematics: the vendor URDF's joint
# origins (parent -> joint frame), each joint a revolute about its local z. SI units.
model: elite_ec66
vendor: Elite Robots
kinematics:
  joints:
    - {xyz: [0.0, 0.0, 0.096], rpy: [0.0, 0.0, 3.141592653589793]}
    - {xyz: [0.0, 0.0, 0.0], rpy: [1.5707963267948966, -1.5707963267948966, 0.0]}
    - {xyz: [0.0, 0.418, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
    - {xyz: [0.398, 0.0, 0.122], rpy: [0.0, 0.0, 0.0]}
    - {xyz: [0.0, 0.098, 0.0], rpy: [1.5707963267948966, 0.0, -3.141592653589793]}
    - {xyz: [0.0, -0.089, 0.0], rpy: [-1.5707963267948966, 0.0, 3.141592653589793]}
  tcp: {xyz: [0.0, 0.0, 0.16], rpy: [0.0, 0.0, 0.0]}  # flange -> gripper TCP (between pads)
limits:
  position_lower: [-6.2832, -6.2832, -2.7925, -6.2832, -6.2832, -6.2832]
  position_upper: [6.2832, 6.2832, 2.7925, 6.2832, 6.2832, 6.2832]
  velocity: [2.62, 2.62, 3.32, 4.54, 4.54, 4.54]
  # Planning limits (the arm accepts more); chosen for smooth, repeatable picks.
  acceleration: [5.0, 5.0, 6.0, 8.0, 8.0, 8.0]
  jerk: [40.0, 40.0, 50.0, 80.0, 80.0, 80.0]
# Home: TCP at (0.28, -0.34, 0.40) m, tool z straight down, tool x along base x (yaw 0);
# inside the workspace box, elbow up, near the bin, and out of the camera's view of the
# pick area with the gripper's capsules (54 mm clear: motion.visibility; the earlier
# home at (0.30, -0.20, 0.40) hid a corner of the pick area from System I's camera).
home: [-1.162532, -1.686292, 1.332783, -1.217288, 1.570796, -2.733328]
# Link capsules (RobotModel.link_capsules; the camera twin renders them, motion.visibility
# checks them against the camera's view of the pick area). Link i runs from frame i (0:
# the base) to joint i + 1, its tube offset_m along joint i's axis; radius_m covers the
# joint housings at its ends. The upper-arm and forearm offsets are the lateral
# positions of those links' centres of mass in the vendor URDF (elite_description
# ec66: link2 z 0.139 m, link3 z 0.028 m): the tubes sit beside the kinematic chain, as on
# the real arm. ASSUMPTION (no drawing at hand): joint modules about 0.13 m across at the
# shoulder and elbow, 0.09 m at the wrist; the base 0.16 m.
# Gripper (DH AG-95, configs/grippers/dh_ag95.yaml): body from the flange to the palm's
# underside (TCP 0.16 + pad 0.04 / 2 - finger length 0.065 = 0.115 m), radius the half
# diagonal of its 0.13 x 0.06 m footprint; a finger either side, its axis with the jaws
# fully open (0.095 / 2 + 0.008 / 2 m pad), radius the half diagonal of the 0.008 x 0.02 m
# pad (rounded up), to the pad's bottom (0.04 / 2 m past the TCP).
geometry:
  links:
    - {radius_m: 0.08}                   # base -> joint 1
    - {radius_m: 0.07}                   # joint 1 -> 2 (zero length: the shoulder)
    - {radius_m: 0.065, offset_m: 0.139}  # upper arm
    - {radius_m: 0.055, offset_m: 0.028}  # forearm (the wrist-1 housing at its end)
    - {radius_m: 0.045}                  # wrist 1 -> 2
    - {radius_m: 0.045}                  # wrist 2 -> 3 (the flange)
  tool: {radius_m: 0.072, length_m: 0.115, fingers_radius_m: 0.013,
         fingers_spread_m: 0.0515, fingers_reach_m: 0.02}
driver_defaults:  # hal/arms/elite.py (JSON-RPC)
  host: 192.168.1.200
  port: 8055  # JSON-RPC commands
  monitor_port: 8056  # 8 ms binary monitor stream
  timeout_s: 2.0  # per command
