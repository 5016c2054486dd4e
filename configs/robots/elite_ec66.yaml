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
# Home: TCP at (0.30, -0.20, 0.40) m, tool z straight down, tool x along base x (yaw 0);
# inside the workspace box, off the camera's view of the pick area, elbow up.
home: [-0.933184, -1.875942, 1.477792, -1.172646, 1.570796, -2.503980]
driver_defaults:  # hal/arms/elite.py (JSON-RPC)
  host: 192.168.1.200
  port: 8055  # JSON-RPC commands
  monitor_port: 8056  # 8 ms binary monitor stream
  timeout_s: 2.0  # per command
