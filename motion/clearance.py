"""Does a joint path keep the arm and the open gripper clear of the observed scene?

The grasp planner checks the pads' swept volumes from the approach height down; the moves
between (home or the bin → above the object) are joint-space moves that nothing checked.
In MuJoCo a transit from home swept the open fingers through a standing bottle and a mug
and threw both off the table (System II scenario 3 seed 4, no overlap: 2 of 4 objects
placed). Points are the observed cloud (base frame); the arm is its link and gripper
capsules (RobotModel.capsule_arrays).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from motion.robot import RobotModel


def capsule_point_distances(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray,
                            points: np.ndarray) -> np.ndarray:
    """Distance (n, N) from each of N points to the surface of each of n capsules
    (segment p0–p1, radius); negative inside."""
    d = p1 - p0  # (n, 3)
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    rel = points[None, :, :] - p0[:, None, :]  # (n, N, 3)
    s = np.clip(np.einsum("nkj,nj->nk", rel, d) / length2[:, None], 0.0, 1.0)
    nearest = p0[:, None, :] + s[..., None] * d[:, None, :]
    return np.linalg.norm(points[None, :, :] - nearest, axis=2) - radius[:, None]


class SceneObstacles:
    """The observed scene's points (N, 3), base frame, in a KD-tree built once for every
    path checked against them."""

    def __init__(self, points_base: np.ndarray) -> None:
        self.points = np.asarray(points_base, dtype=float).reshape(-1, 3)
        self._tree = cKDTree(self.points) if len(self.points) else None

    def first_hit(self, model: RobotModel, q_path: np.ndarray,
                  clearance_m: float) -> tuple[int, str, np.ndarray] | None:
        """The first configuration of q_path (K, 6) at which a capsule comes within
        clearance_m of a point: (sample index, capsule name, the point), or None. The tree
        gives the candidates near spheres strung along each capsule (spacing at most its
        radius); the exact capsule distance decides."""
        if self._tree is None:
            return None
        for k, q in enumerate(np.asarray(q_path, dtype=float)):
            p0, p1, r = model.capsule_arrays(q)
            lengths = np.linalg.norm(p1 - p0, axis=1)
            counts = np.maximum(2, np.ceil(lengths / np.maximum(r, 1e-3)).astype(int) + 1)
            centres = np.vstack([p0[i] + np.linspace(0.0, 1.0, n)[:, None] * (p1[i] - p0[i])
                                 for i, n in enumerate(counts)])
            step = np.repeat(lengths / (counts - 1), counts)
            reach = np.repeat(r, counts) + clearance_m + 0.5 * step
            near = self._tree.query_ball_point(centres, reach)
            candidates = np.unique(np.fromiter((j for js in near for j in js), dtype=np.int64))
            if len(candidates) == 0:
                continue
            dist = capsule_point_distances(p0, p1, r, self.points[candidates])
            hit = np.argwhere(dist < clearance_m)
            if len(hit):
                i, j = hit[np.argmin(dist[hit[:, 0], hit[:, 1]])]
                return k, model.capsule_names[i], self.points[candidates[j]]
        return None

