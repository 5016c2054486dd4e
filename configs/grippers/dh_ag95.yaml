# DH-Robotics AG-95 parallel gripper (Modbus RTU over RS-485).
model: dh_ag95
vendor: DH-Robotics
max_opening_m: 0.095
min_width_m: 0.002
finger_depth_m: 0.04
finger_width_m: 0.02
finger_thickness_m: 0.008
close_time_s: 0.8
