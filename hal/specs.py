"""Device specs handed to drivers: plain dataclasses built by `cell` from validated YAML."""

from __future__ import annotations

from dataclasses import dataclass

from hal.base import CameraIntrinsics


@dataclass(frozen=True)
class DepthNoise:
    """Per-device depth-noise model used by the camera twin (metres).

    sigma(z) = relative_sigma * z + quadratic_sigma_per_m * z**2 (+ quantisation to quantum_m),
    plus dropout of pixels at depth edges (edge_dropout_prob where the depth jumps by more
    than edge_jump_m between neighbours) and random holes (hole_fraction of the image in
    blobs of hole_radius_px)."""

    relative_sigma: float = 0.0
    quadratic_sigma_per_m: float = 0.0
    quantum_m: float = 0.0
    edge_jump_m: float = 0.01
    edge_dropout_prob: float = 0.0
    hole_fraction: float = 0.0
    hole_radius_px: int = 3


@dataclass(frozen=True)
class DepthArtefacts:
    """Device artefacts the camera twin adds when a world's realism has `sensor` on
    (simulators/realism.py; metres, pixels; the defaults add none).

    Stereo (D455): flying pixels (flying_prob of the pixels within flying_width_px of a
    depth jump above flying_jump_m take a depth between the two sides), occlusion shadows
    of a second imager stereo_baseline_m along the camera x axis (0: none), speckle
    dropout clusters (speckle_density centres per pixel, radius speckle_radius_px).
    Structured light (AiNSTEC): no return where albedo × cos(projector incidence) is below
    dark_albedo, nor where a glossy surface's highlight gloss · cos(normal, half-vector)^
    specular_exponent exceeds specular_saturation (exponent 0: none); the projector sits
    at projector_offset_m in the camera frame."""

    flying_prob: float = 0.0
    flying_width_px: int = 2
    flying_jump_m: float = 0.01
    stereo_baseline_m: float = 0.0
    speckle_density: float = 0.0
    speckle_radius_px: int = 2
    dark_albedo: float = 0.0
    projector_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    specular_exponent: float = 0.0
    specular_saturation: float = 1.0


@dataclass(frozen=True)
class CameraSpec:
    model: str
    intrinsics: CameraIntrinsics
    depth_min_m: float
    depth_max_m: float
    noise: DepthNoise
    serial: str = ""
    has_color: bool = True
    capture_time_s: float = 0.0  # one capture, exposure to frame (the cell waits this long)
    artefacts: DepthArtefacts = DepthArtefacts()


@dataclass(frozen=True)
class GripperSpec:
    """Parallel-jaw gripper. TCP sits between the fingertip pads; jaws close along TCP x."""

    model: str
    max_opening_m: float
    min_width_m: float = 0.002  # a closed width below this means nothing is held
    finger_depth_m: float = 0.04  # pad length along the tool z axis
    finger_width_m: float = 0.02  # pad extent along TCP y
    finger_thickness_m: float = 0.008  # pad extent along TCP x (outside the opening)
    # Collision boxes for grasp planning: the palm's underside this far above the tips,
    # its footprint (TCP x × TCP y), and the clearance kept around pads and palm.
    finger_length_m: float = 0.06
    palm_width_m: float = 0.12
    palm_thickness_m: float = 0.06
    collision_clearance_m: float = 0.003
    close_time_s: float = 0.6
    # Force limit of the jaws (N): the physics twin (sim.physics: mujoco) squeezes with it.
    grip_force_n: float = 60.0
