"""Transit clearance (motion.clearance): the arm's and the open gripper's capsules against
the observed scene's points along a joint path, and the cell going over the scene when a
direct transit would sweep through a standing object."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cell.config import load_system, with_cell
from cell.runner import RunOptions, run_cell
from cell.wiring import build_devices
from motion.clearance import SceneObstacles, capsule_point_distances
from motion.ik import solve_ik
from motion.trajectory import plan_joint_move

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_capsule_point_distances_are_exact():
    p0, p1, r = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]), np.array([0.1])
    points = np.array([[0.5, 0.3, 0.0],    # beside the middle: 0.3 - 0.1
                       [-0.4, 0.0, 0.3],   # beyond an end: 0.5 - 0.1
                       [0.2, 0.05, 0.0]])  # inside
    np.testing.assert_allclose(capsule_point_distances(p0, p1, r, points), [[0.2, 0.4, -0.05]])


@pytest.fixture(scope="module")
def model():
    cfg = load_system(CONFIGS / "system2.yaml")
    return build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf).model


def test_a_point_on_the_path_is_hit_where_the_gripper_first_reaches_it(model):
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [0.50, 0.15, 0.12]
    move = plan_joint_move(model.home_rad, solve_ik(model, T, model.home_rad), model.limits)
    k_mid = len(move.q_rad) // 2
    p0, p1, _ = model.capsule_arrays(move.q_rad[k_mid])
    on_finger = 0.5 * (p0[-1] + p1[-1])  # the middle of a finger, half-way along the path
    hit = SceneObstacles(on_finger[None, :]).first_hit(model, move.q_rad, clearance_m=0.01)
    assert hit is not None
    k, link, point = hit
    assert k <= k_mid and link.startswith("gripper") and np.allclose(point, on_finger)
    # Between the open fingers, at the TCP itself, there is room.
    tcp_end = model.fk(move.q_rad[-1])[:3, 3]
    assert SceneObstacles(tcp_end[None, :]).first_hit(model, move.q_rad[-1:], clearance_m=0.01) is None
    # The same path past a point 10 cm below its end, and no points at all: clear.
    below_end = model.fk(move.q_rad[-1])[:3, 3] - [0.0, 0.0, 0.10]
    assert SceneObstacles(below_end[None, :]).first_hit(model, move.q_rad, clearance_m=0.01) is None
    assert SceneObstacles(np.zeros((0, 3))).first_hit(model, move.q_rad, clearance_m=0.01) is None


@pytest.mark.integration
def test_a_transit_from_home_goes_over_a_standing_bottle_instead_of_through_it(tmp_path):
    # MuJoCo, System II scenario 3 seed 4, capture at home: the direct transit to the
    # second object swept the open fingers through a bottle and a mug and threw both off
    # the table (2 of 4 placed). Now it goes over them: all four placed, none thrown.
    cfg = with_cell(load_system(CONFIGS / "system2.yaml"), overlap_capture=False)
    devices = build_devices(cfg, sim=True, scenario=3, seed=4, speed_factor=math.inf,
                            physics="mujoco")
    report = run_cell(cfg, devices, RunOptions(True, 3, 4, 20, math.inf), tmp_path)
    records = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    assert report["objects_picked"] == report["objects_total"] == 4
    devices.sim.come_to_rest()
    assert devices.sim.objects_placed == 4
    assert all(o.T_base_obj[2, 3] > -0.1 for o in devices.sim.world.objects)  # none on the floor
    assert [r["outcome"] for r in records].count("placed") == 4
