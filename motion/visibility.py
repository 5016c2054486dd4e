"""Is the arm in the camera's view of the pick area? Pure geometry on the robot model.

The view volume of the pick area is the convex hull of the camera centre and the eight
corners of the pick-area box (base frame): every ray from the camera to a point of the
pick area lies in it, so an arm outside it hides nothing of the pick area. The arm is
the capsules of `RobotModel.capsule_arrays` (links and gripper), plus an optional sphere
around the TCP for a held object.

Distances are exact (up to rounding): the distance between a segment S and a convex
polytope P is the largest gap max_w [min_S w·x − max_P w·y] over unit axes w, attained at
w = (closest point of S − closest point of P) / distance. That direction is always one of
a finite set of candidates, by the kinds of closest features: a facet normal of P (S
meets a face), cross(S's direction, an edge of P) (two interiors), the perpendicular from
an end of S to an edge line, the perpendicular from a vertex of P to S's line, or end
minus vertex. Any axis's gap is a lower bound on the distance, so the facet normals alone
give a cheap first pass that proves most capsules clear; only the others are tested on
every candidate.
"""

from __future__ import annotations

from itertools import product

import numpy as np
from scipy.spatial import ConvexHull

from motion.robot import RobotModel


def _unit_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """v / |v| along the last axis and a mask of the rows long enough to normalise."""
    n = np.linalg.norm(v, axis=-1)
    ok = n > 1e-9
    return v / np.where(ok, n, 1.0)[..., None], ok


class ViewVolume:
    """Convex hull of the camera centre and the pick-area box corners, in base."""

    def __init__(self, T_base_cam: np.ndarray, pick_min_m, pick_max_m) -> None:
        T = np.asarray(T_base_cam, dtype=float)
        lo, hi = np.asarray(pick_min_m, dtype=float), np.asarray(pick_max_m, dtype=float)
        if T.shape != (4, 4) or lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError("ViewVolume needs a 4×4 camera pose and a pick box with min < max")
        self.camera_m = T[:3, 3].copy()
        points = np.vstack([self.camera_m, np.array(list(product(*zip(lo, hi))))])
        hull = ConvexHull(points)
        self.vertices_m = points[hull.vertices]
        # Facet planes n·x + d <= 0 inside (coplanar triangles merged).
        planes = np.unique(np.round(hull.equations, 12), axis=0)
        self._normals = planes[:, :3]
        self._offsets = planes[:, 3]
        # Edge directions of the triangulation (diagonals of merged facets included:
        # an extra axis only adds a candidate, never a wrong answer).
        edges = {tuple(sorted((int(a), int(b)))) for tri in hull.simplices
                 for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))}
        self._edge_a = np.array([points[a] for a, _ in sorted(edges)])
        dirs, _ = _unit_rows(np.array([points[b] - points[a] for a, b in sorted(edges)]))
        self._edge_u = dirs

    # ------------------------------------------------------------------ distances
    def contains(self, p_base: np.ndarray, tol_m: float = 0.0) -> np.ndarray:
        """Whether points (…, 3) lie inside (or within tol_m of every facet plane)."""
        p = np.asarray(p_base, dtype=float)
        return np.all(p @ self._normals.T + self._offsets <= tol_m, axis=-1)

    def segment_distances(self, p0: np.ndarray, p1: np.ndarray,
                          stop_above_m: np.ndarray | None = None) -> np.ndarray:
        """Distance (m) from each segment p0[i]–p1[i] (n, 3) to the volume; 0 when it
        meets it. With `stop_above_m` (n,), a segment already proven farther than its
        entry by the facet normals gets that lower bound instead of its exact distance."""
        p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
        # First pass: facet normals (gap along n: min over the segment of n·x + d).
        s0 = p0 @ self._normals.T + self._offsets
        s1 = p1 @ self._normals.T + self._offsets
        dist = np.maximum(np.minimum(s0, s1).max(axis=1), 0.0)
        # An end inside the volume: distance 0, nothing more to prove.
        inside = (s0.max(axis=1) <= 0.0) | (s1.max(axis=1) <= 0.0)
        open_ = ~inside if stop_above_m is None else ~inside & (dist <= stop_above_m)
        todo = np.flatnonzero(open_)
        if len(todo):
            dist[todo] = np.maximum(dist[todo], self._candidate_gaps(p0[todo], p1[todo]))
        return dist

    def _candidate_gaps(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """Largest gap over the non-facet candidate axes, per segment (n,)."""
        V, A, E = self.vertices_m, self._edge_a, self._edge_u
        d = p1 - p0
        length = np.linalg.norm(d, axis=1)
        u = d / np.where(length > 1e-9, length, 1.0)[:, None]
        axes = []
        # Two interiors: cross(segment direction, edge direction).  (n, E, 3)
        axes.append(np.cross(u[:, None, :], E[None, :, :]))
        # An end of the segment against an edge line.  (n, 2E, 3)
        for p in (p0, p1):
            r = p[:, None, :] - A[None, :, :]
            axes.append(r - np.einsum("nej,ej->ne", r, E)[..., None] * E[None, :, :])
        # A vertex against the segment's line, and an end against a vertex.  (n, V, 3)
        r = V[None, :, :] - p0[:, None, :]
        axes.append(r - np.einsum("nvj,nj->nv", r, u)[..., None] * u[:, None, :])
        axes.append(r)
        axes.append(V[None, :, :] - p1[:, None, :])
        W, ok = _unit_rows(np.concatenate(axes, axis=1))  # (n, K, 3)
        proj_v = np.einsum("nkj,vj->nkv", W, V)
        proj_0 = np.einsum("nkj,nj->nk", W, p0)
        proj_1 = np.einsum("nkj,nj->nk", W, p1)
        seg_lo, seg_hi = np.minimum(proj_0, proj_1), np.maximum(proj_0, proj_1)
        gap = np.maximum(seg_lo - proj_v.max(axis=2), proj_v.min(axis=2) - seg_hi)
        gap = np.where(ok, gap, -np.inf)
        return np.maximum(gap.max(axis=1), 0.0)

    # ------------------------------------------------------------------ the arm
    def _arm(self, model: RobotModel, q: np.ndarray,
             held_radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p0, p1, r = model.capsule_arrays(q)
        if held_radius_m > 0.0:
            tcp = model.fk(q)[None, :3, 3]
            p0, p1 = np.vstack([p0, tcp]), np.vstack([p1, tcp])
            r = np.append(r, float(held_radius_m))
        return p0, p1, r

    def clearance_m(self, model: RobotModel, q: np.ndarray, held_radius_m: float = 0.0) -> float:
        """Smallest distance (m) between the arm's surface (capsules, held-object sphere)
        and the volume; 0 or less when the arm is inside it (then -radius at most)."""
        p0, p1, r = self._arm(model, q, held_radius_m)
        return float(np.min(self.segment_distances(p0, p1) - r))

    def occluded_by(self, model: RobotModel, q: np.ndarray, held_radius_m: float = 0.0,
                    margin_m: float = 0.01) -> bool:
        """True when any link or gripper capsule at joints q (rad), or a sphere of
        `held_radius_m` around the TCP (a held object), comes within `margin_m` of the
        view volume, i.e. the arm may hide part of the pick area from the camera."""
        p0, p1, r = self._arm(model, q, held_radius_m)
        reach = r + float(margin_m)
        return bool(np.any(self.segment_distances(p0, p1, stop_above_m=reach) <= reach))

    def first_clear_index(self, model: RobotModel, q_samples: np.ndarray,
                          held_radius_m: float = 0.0, margin_m: float = 0.01) -> int | None:
        """The first index of `q_samples` (N, 6) from which every sample is clear of the
        view volume (0: all are; None: the last one is not). Walks back from the end, so
        a clear tail costs one check per sample and stops at the first occluded one."""
        q_samples = np.asarray(q_samples, dtype=float)
        for i in range(len(q_samples) - 1, -1, -1):
            if self.occluded_by(model, q_samples[i], held_radius_m, margin_m):
                return None if i == len(q_samples) - 1 else i + 1
        return 0
