# Robotiq 2F-85 adaptive parallel gripper (Modbus RTU over RS-485).
model: robotiq_2f85
vendor: Robotiq
max_opening_m: 0.085
min_width_m: 0.002
finger_depth_m: 0.038
finger_width_m: 0.022
finger_thickness_m: 0.008
close_time_s: 0.7
