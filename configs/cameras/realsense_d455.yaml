# Intel RealSense D455 (active stereo, 95 mm baseline). Paper: 1280x720, 2 % depth accuracy
# (datasheet: < 2 % at 4 m). Intrinsics are typical factory values for 1280x720.
model: realsense_d455
vendor: Intel
resolution: {width: 1280, height: 720}
intrinsics: {fx: 640.0, fy: 640.0, cx: 639.5, cy: 359.5}
depth_range_m: [0.4, 6.0]
has_color: true
noise:  # stereo: sigma grows with z^2 (subpixel 0.08 px, f 640 px, b 95 mm -> 1.3 mm/m^2)
  relative_sigma: 0.0
  quadratic_sigma_per_m: 0.0013
  quantum_m: 0.001  # z16 at the default depth unit of 1 mm
  edge_jump_m: 0.008
  edge_dropout_prob: 0.6
  hole_fraction: 0.01
  hole_radius_px: 3
artefacts:  # realism `sensor` only (simulators/realism.py): what active stereo adds
  flying_prob: 0.5  # mixed depths (between the two sides) on half the pixels within 2 px of a jump
  flying_width_px: 2
  flying_jump_m: 0.008
  # The right imager, 95 mm along camera x: occlusion shadows left of tall objects, as wide
  # as their disparity jump, and the invalid band along the image's left edge.
  stereo_baseline_m: 0.095
  speckle_density: 0.0003  # dropout clusters per pixel (~0.25 % of the image)
  speckle_radius_px: 2
# One capture: a frame at 30 fps (33 ms exposure and stereo matching) plus USB readout.
# ASSUMPTION: 0.05 s in all (no datasheet figure for trigger-to-frame latency).
capture_time_s: 0.05
driver_defaults:
  serial: ""
