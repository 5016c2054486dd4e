"""`cell eval grasping`: its figures from episode results (cell.eval_grasping._figures): a
stacked pair carried into the bin by one attempt, and an object let go over the bin that
did not come to rest in it; and one episode end to end."""

from __future__ import annotations

from collections import Counter

import numpy as np

from cell.eval_grasping import _figures

SCENE = (np.array([0, 1, 1, 1]), [np.array([1, 2, 3])], [0.9])  # one object, recognised


def _episode(seed: int, objects: int, placed: int, attempts: int, successes: int,
             reasons: Counter | None = None) -> dict:
    row = {"seed": seed, "objects": objects, "placed": placed, "attempts": attempts,
           "successes": successes, "sim_s": 36.0, "end_state": "done"}
    return {"scene": SCENE, "reasons": reasons or Counter(), "row": row,
            "timing": {"seed": seed, "wall_s": 1.0}}


def test_a_pair_lifted_by_one_attempt_counts_one_success_and_two_placed():
    # 7 objects cleared in 6 attempts: one attempt carried its target's top neighbour too
    f = _figures("configs/system2.yaml", 5, "cdrgp", 0, "mujoco", True,
                 [_episode(0, 7, 7, 6, 6)])
    assert f["grasp_success"] == 100.0  # not 7 / 6
    assert f["clearance"] == 100.0
    assert f["extra_placed"] == 1


def test_an_object_not_at_rest_in_the_bin_is_a_failed_attempt():
    lost = Counter({"placed: released over the bin, not at rest in it": 1})
    f = _figures("configs/system1.yaml", 2, "cdrgp", 0, "mujoco", True,
                 [_episode(0, 5, 4, 5, 4, lost), _episode(1, 5, 5, 5, 5)])
    assert f["grasp_success"] == 90.0 and f["clearance"] == 90.0
    assert f["extra_placed"] == 0
    assert f["failure_reasons"] == {"placed: released over the bin, not at rest in it": 1}


def test_one_episode_end_to_end_gives_every_figure():
    """`cell eval grasping`'s whole path on the geometric twin: an episode, the labelled
    first capture scored for recognition, the figures."""
    from cell.eval_grasping import eval_grasping

    out = eval_grasping("configs/system2.yaml", 1, 1, 0)
    assert (out["episodes"], out["physics"], out["method"]) == (1, "geometric", "cdrgp")
    assert 0 < out["recognition_rate"] <= 100
    assert out["clearance"] == 100.0 and out["grasp_success"] > 0
    assert len(out["runs"]) == 1 and out["runs"][0]["placed"] == out["runs"][0]["objects"]
