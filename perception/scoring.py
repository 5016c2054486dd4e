"""ScoreNet‡ (paper eq. 5) and the grasp order of Alg. 1."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from perception.errors import InvalidInput, checked_points
from perception.types import Instance, TablePlane


def height_score(p_base_instance: np.ndarray, table: TablePlane, height_ref_m: float) -> float:
    """H_m of eq. 5: the instance's mean height above the table, normalised.

    H_m = clip(mean_j(h_j) / height_ref_m, 0, 1), h_j the signed distance of point j from
    the fitted table plane. The paper adds the "average height" to a score S_f ∈ [0, 1]
    without giving units; dividing by a reference height and clipping makes the two terms
    commensurate, so α keeps its meaning as a weight, and objects taller than the reference
    all get the full height bonus (the paper's aim is only to prefer higher objects)."""
    p = checked_points(p_base_instance, 3, "instance points")
    if not height_ref_m > 0:
        raise InvalidInput(f"height_ref_m must be > 0, got {height_ref_m}")
    mean_height_m = float(np.mean(table.height_above(p)))
    return float(np.clip(mean_height_m / height_ref_m, 0.0, 1.0))


def scorenet_ddagger(n_points: int, s_f: float, h_m: float, n_theta: int,
                     alpha: float) -> float:
    """SC of eq. 5: −1 when the proposal has fewer than N_θ points (a fragment, treated as a
    false positive), otherwise α · S_f + (1 − α) · H_m."""
    for name, value in (("s_f", s_f), ("h_m", h_m), ("alpha", alpha)):
        if not 0.0 <= value <= 1.0:
            raise InvalidInput(f"{name} must be in [0, 1], got {value}")
    if n_points < 0 or n_theta < 0:
        raise InvalidInput(f"point counts must be ≥ 0, got n_points={n_points}, "
                           f"n_theta={n_theta}")
    if n_points < n_theta:
        return -1.0
    return alpha * s_f + (1.0 - alpha) * h_m


def grasp_order(instances: Sequence[Instance], c_theta: float) -> list[Instance]:
    """Alg. 1, lines 13–17: the instances worth grasping, best first.

    Keeps instances with SC ≥ C_θ sorted by SC, highest first (ties by instance_id, so the
    order is reproducible). When max(SC) < C_θ the list is empty: Alg. 1 stops. C_θ must be
    in [0, 1], so eq. 5's rejected proposals (SC = −1) can never be chosen."""
    if not 0.0 <= c_theta <= 1.0:
        raise InvalidInput(f"c_theta must be in [0, 1], got {c_theta}")
    chosen = [inst for inst in instances if inst.score >= c_theta]
    return sorted(chosen, key=lambda inst: (-inst.score, inst.instance_id))


def nothing_to_grasp(instances: Sequence[Instance], c_theta: float) -> str:
    """Why Alg. 1 stops when grasp_order is empty, naming the instances the side-cut rule
    (PerceptionParams.side_cut_voxels) took out, so an operator knows to look at the pick
    area's sides."""
    reason = f"no instance scores >= C_theta={c_theta}"
    cut = sum(inst.cut_by_side for inst in instances)
    if cut:
        reason += (f" ({cut} instance(s) reach a side of the pick area and score -1: "
                   f"side_cut_voxels)")
    return reason
