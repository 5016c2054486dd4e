# AiNSTEC PRO L 200 (structured-light industrial 3D camera). Paper: 1624x1240, 0.1 % depth
# accuracy. Intrinsics are the nominal defaults; a real unit reports its own.
model: ainstec_pro_l_200
vendor: AiNSTEC
resolution: {width: 1624, height: 1240}
intrinsics: {fx: 1750.0, fy: 1750.0, cx: 811.5, cy: 619.5}
depth_range_m: [0.45, 1.6]
has_color: true
noise:  # dense structured light: ~0.1 % of depth, almost no dropout
  relative_sigma: 0.001
  quadratic_sigma_per_m: 0.0
  quantum_m: 0.0
  edge_jump_m: 0.01
  edge_dropout_prob: 0.05
  hole_fraction: 0.0
  hole_radius_px: 2
artefacts:  # realism `sensor` only (simulators/realism.py): what structured light adds
  dark_albedo: 0.1  # no return where albedo x cos(incidence) < 0.1 (black print, dark plastic)
  # ASSUMPTION: projector 120 mm along camera x (no datasheet value found).
  projector_offset_m: [0.12, 0.0, 0.0]
  specular_exponent: 200  # Phong lobe: ~5 deg half width
  specular_saturation: 0.35  # highlights above this (gloss x lobe) saturate: no return
# One capture: a structured-light pattern sequence, decoding and transfer of a
# 1624x1240 cloud. ASSUMPTION: 0.4 s (no datasheet value found).
capture_time_s: 0.4
driver_defaults:
  serial: ""
