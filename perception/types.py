"""Perception data: clouds, instances, grasp candidates (base frame, metres, radians)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from perception.errors import InvalidInput


@dataclass
class PointCloud:
    p_base: np.ndarray  # (N, 3) float64, robot base frame
    rgb: np.ndarray | None = None  # (N, 3) uint8


@dataclass(frozen=True)
class TablePlane:
    """Table top {p : normal · p = offset_m} in the base frame; `normal` is a unit vector
    pointing up (normal[2] > 0), so `height_above` is positive above the table."""

    normal: np.ndarray  # (3,)
    offset_m: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.isfinite(self.offset_m):
            raise InvalidInput(f"table plane needs a finite (3,) normal, got {self.normal!r}")
        if abs(np.linalg.norm(n) - 1.0) > 1e-6 or n[2] <= 0.0:
            raise InvalidInput(f"table plane normal must be a unit vector pointing up, got {n}")
        object.__setattr__(self, "normal", n)

    @classmethod
    def horizontal(cls, z_m: float) -> "TablePlane":
        return cls(np.array([0.0, 0.0, 1.0]), float(z_m))

    def height_above(self, p_base: np.ndarray) -> np.ndarray:
        """Signed distance of (N, 3) points from the plane, metres, positive above."""
        return np.asarray(p_base, dtype=float) @ self.normal - self.offset_m

    def z_at(self, x_m: float, y_m: float) -> float:
        """z of the table top below (x, y)."""
        n = self.normal
        return float((self.offset_m - n[0] * x_m - n[1] * y_m) / n[2])


@dataclass
class Instance:
    """One detected object proposal.

    `score` is SC of paper eq. 5 (−1 when the proposal has fewer than N_θ points);
    `s_f` the proposal score, `h_m` the normalised mean height (both in [0, 1])."""

    instance_id: int
    point_idx: np.ndarray  # indices into the PointCloud given to the detector
    center_base: np.ndarray  # (3,), paper's C_i, base frame
    score: float
    s_f: float
    h_m: float
    n_points: int


@dataclass(frozen=True)
class PerceptionParams:
    """Parameters from the paper (Experiment Settings) plus the baseline's own."""

    voxel_size_m: float = 0.005
    n_theta: int = 60  # N_θ, minimum points of a proposal (eq. 5)
    alpha: float = 0.3  # α, weight of S_f (eq. 5)
    c_theta: float = 0.5  # C_θ, confidence threshold (Alg. 1)
    d_theta: int = 2  # d_θ, density threshold (Alg. 1)
    height_ref_m: float = 0.03  # H_m = clip(mean height above table / height_ref_m, 0, 1)
    cluster_radius_m: float = 0.01  # baseline Euclidean clustering radius
    plane_distance_m: float = 0.004  # baseline table-plane inlier distance


@dataclass
class GraspCandidate:
    instance_id: int
    T_base_tcp: np.ndarray  # 4×4 grasp pose: tool z down, jaws closing along tool x
    yaw_rad: float  # paper eq. 4, about base z
    width_m: float  # object extent across the jaws
    center_base: np.ndarray  # (3,)
    top_z_m: float  # highest point of the instance


class Detector(Protocol):
    def detect(self, cloud: PointCloud, workspace_min_m: np.ndarray,
               workspace_max_m: np.ndarray) -> list[Instance]: ...

    def table_plane(self) -> TablePlane:
        """The table plane found by the latest detect() (grasp height, eq. 5's H_m)."""
        ...
