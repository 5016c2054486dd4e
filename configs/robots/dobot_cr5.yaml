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
driver_defaults:  # hal/arms/dobot.py (TCP/IP protocol V4)
  host: 192.168.5.1
  port: 29999  # dashboard
  feedback_port: 30004  # 8 ms feedback packets
  timeout_s: 2.0  # per dashboard command
