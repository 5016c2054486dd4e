"""Grasp planning on the observed scene (perception.grasp_planner): synthetic voxel clouds
of boxes on a table, then one full simulated cell on a stacked scene."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from perception.errors import InvalidInput
from perception.grasp import grasp_pose
from perception.grasp_planner import (EXCLUDED, NOT_ANTIPODAL, PADS, TOO_WIDE,
                                      FailedGrasp, GripperGeometry, plan_grasps,
                                      scene_from_voxels)
from perception.types import Instance, PerceptionParams, SceneCloud, TablePlane

TABLE = TablePlane.horizontal(0.0)
PITCH = 0.005  # the detector's voxel size
# DH AG-95-like jaws (configs/grippers/dh_ag95.yaml).
GRIPPER = GripperGeometry(opening_m=0.095, min_width_m=0.002, finger_depth_m=0.04,
                          finger_width_m=0.02, finger_thickness_m=0.008, finger_length_m=0.065,
                          palm_width_m=0.13, palm_thickness_m=0.06, clearance_m=0.003)
PARAMS = PerceptionParams()


def _grid(lo: float, hi: float) -> np.ndarray:
    n = max(int(round((hi - lo) / PITCH)), 1)
    return np.linspace(lo, hi, n + 1)


def box(sx: float, sy: float, sz: float, cx: float = 0.0, cy: float = 0.0, z0: float = 0.0,
        sides: bool = True) -> np.ndarray:
    """Voxel-pitch points of an axis-aligned box's top face (and its four sides) standing
    at height z0, as a camera above sees it."""
    xs, ys, zs = _grid(-sx / 2, sx / 2), _grid(-sy / 2, sy / 2), _grid(z0, z0 + sz)
    gx, gy = np.meshgrid(xs, ys)
    faces = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0 + sz)], axis=1)]
    if sides:
        for fixed, along, half in ((0, ys, sx / 2), (1, xs, sy / 2)):
            a, z = np.meshgrid(along, zs[:-1])
            for sign in (-1.0, 1.0):
                f = np.zeros((a.size, 3))
                f[:, fixed], f[:, 1 - fixed], f[:, 2] = sign * half, a.ravel(), z.ravel()
                faces.append(f)
    return np.concatenate(faces) + [cx, cy, 0.0]


def table_points(half: float = 0.15) -> np.ndarray:
    g = _grid(-half, half)
    gx, gy = np.meshgrid(g, g)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def scene_of(*objects: np.ndarray, unassigned: np.ndarray | None = None,
             scores: tuple[float, ...] | None = None) -> tuple[SceneCloud, list[Instance]]:
    """A scene of the table plus `objects` (instance ids 0, 1, ... in order) and
    `unassigned` points; instances as a detector would return them."""
    parts = [table_points()] + list(objects) + ([unassigned] if unassigned is not None else [])
    labels = [np.full(len(parts[0]), -1)] + [np.full(len(o), k) for k, o in enumerate(objects)]
    if unassigned is not None:
        labels.append(np.full(len(unassigned), -1))
    p, lab = np.concatenate(parts), np.concatenate(labels)
    scores = scores or tuple(0.9 - 0.01 * k for k in range(len(objects)))
    instances = [Instance(k, np.flatnonzero(lab == k), o.mean(axis=0), scores[k], 1.0, 1.0,
                          len(o)) for k, o in enumerate(objects)]
    return SceneCloud(p, lab), instances


def _jaw_gap_deg(a: float, b: float) -> float:
    return math.degrees(abs((a - b + math.pi / 2) % math.pi - math.pi / 2))


def plan(scene, instances, **kw):
    return plan_grasps(scene, instances, TABLE, GRIPPER, PARAMS, **kw)


# ---------------------------------------------------------------- collisions
def test_a_pad_path_across_a_neighbour_is_refused_and_a_turned_grasp_chosen():
    """A 25 x 50 mm block with a neighbour 15 mm off its 50 mm face: grasp_pose closes
    across the narrow side (along x), where one pad would come down on the neighbour."""
    target = box(0.025, 0.05, 0.03)
    neighbour = box(0.025, 0.05, 0.03, cx=0.0125 + 0.015 + 0.0125)
    scene, (t, n) = scene_of(target, neighbour)
    old = grasp_pose(target, target.mean(axis=0), TABLE, max_opening_m=GRIPPER.opening_m,
                     finger_depth_m=GRIPPER.finger_depth_m)
    assert _jaw_gap_deg(old.yaw_rad, 0.0) < 1.0  # the scene-blind grasp: across x

    result = plan(scene, [t])
    g = result.plans[0].grasps
    across_x = (np.abs(np.degrees(g.yaw)) < 1.0) & np.all(g.offset == 0, axis=1)
    assert np.any(across_x) and np.all(g.reason[across_x] == PADS)
    assert np.all(g.blocker[across_x] == n.instance_id)
    assert "pads hit instance 1" in result.plans[0].families
    best = result.choices[0]
    assert best.instance_id == t.instance_id
    assert _jaw_gap_deg(best.yaw_rad, 0.0) > 30.0  # turned away from the neighbour
    # the chosen pads' columns are clear of the neighbour
    c, s = math.cos(best.yaw_rad), math.sin(best.yaw_rad)
    rel = neighbour[:, :2] - best.T_base_tcp[:2, 3]
    u, v = rel @ [c, s], rel @ [-s, c]
    half_o = GRIPPER.opening_m / 2
    in_pad = ((np.abs(u) > half_o) & (np.abs(u) < half_o + GRIPPER.finger_thickness_m)
              & (np.abs(v) <= GRIPPER.finger_width_m / 2))
    assert not np.any(in_pad)


def test_an_offset_along_the_jaws_gets_round_a_neighbour_at_one_yaw():
    """With eq. 4's two yaws only (no grid), only one closing fits a 30 x 90 mm bar
    (across its 30 mm side); a post's corner reaches into one pad's column of the centred
    grasp, and the jaws slide along the bar, away from it, instead."""
    from dataclasses import replace

    target = box(0.03, 0.09, 0.03)
    # 20 x 20 mm post whose near edge is 2 mm into the +x pad's column at v = -10..-8 mm
    post = box(0.02, 0.02, 0.05, cx=0.0475 + 0.008 / 2, cy=-0.0105 - 0.01 + 0.002)
    scene, (t, p) = scene_of(target, post)
    result = plan_grasps(scene, [t], TABLE, GRIPPER, replace(PARAMS, grasp_yaw_step_deg=90.0))
    g = result.plans[0].grasps
    centred = np.all(g.offset == 0, axis=1) & (np.abs(np.degrees(g.yaw)) < 1.0)
    assert np.all(g.reason[centred] == PADS)
    best = result.choices[0]
    assert _jaw_gap_deg(best.yaw_rad, 0.0) < 1.0
    assert best.checks["offset_m"][1] > 0  # moved along the jaws, away from the post
    assert best.checks["offset_m"][0] == 0.0


def test_unassigned_points_are_obstacles_too():
    target = box(0.025, 0.05, 0.03)
    clutter = box(0.025, 0.05, 0.03, cx=0.04)  # seen, but in no instance
    scene, (t,) = scene_of(target, unassigned=clutter)
    g = plan(scene, [t]).plans[0].grasps
    across_x = (np.abs(np.degrees(g.yaw)) < 1.0) & np.all(g.offset == 0, axis=1)
    assert np.all(g.reason[across_x] == PADS) and np.all(g.blocker[across_x] == -1)


def test_unassigned_points_in_and_along_the_target_are_its_own():
    """Voxels of a lying can that its proposal missed (scattered over it, a seam: D455
    noise, MuJoCo scenario 4) blocked every grasp of it as "unassigned points between
    the jaws"; joined to the target they are held, not avoided. Clutter farther than
    grasp_join_radius_m stays an obstacle (the test above)."""
    from dataclasses import replace

    whole = box(0.06, 0.12, 0.05)
    rng = np.random.default_rng(0)
    missed = (np.abs(whole[:, 1]) < 0.004) | (rng.random(len(whole)) < 0.2)
    scene, (t,) = scene_of(whole[~missed], unassigned=whole[missed])
    no_join = plan_grasps(scene, [t], TABLE, GRIPPER, replace(PARAMS, grasp_join_radius_m=1e-6))
    assert not no_join.choices and "unassigned points between the jaws" in no_join.plans[0].families
    result = plan(scene, [t])
    assert result.choices and result.choices[0].instance_id == t.instance_id


def test_a_missed_part_chained_to_the_target_is_its_own_unless_it_touches_another():
    """A 60 mm cube 50 mm tall whose instance holds only what lies above 35 mm (the open
    model's foreground left out its lower sides): the missed sides reach 35 mm below the
    instance, farther than grasp_join_radius_m, and join it through the chain of their
    voxels, so the pads go down to the cube's middle instead of stopping over "unassigned
    points between the jaws". Touching another instance's block, the chain stays an
    obstacle."""
    cube = box(0.06, 0.06, 0.05)
    found = cube[:, 2] >= 0.035
    scene, (t,) = scene_of(cube[found], unassigned=cube[~found])
    best = plan(scene, [t]).choices[0]
    assert best.checks["tip_z_m"] < 0.02 and best.checks["depth_set_by"] != "between"
    neighbour = box(0.03, 0.03, 0.02, cx=0.03 + 0.015 + 0.004)
    scene, (t, _) = scene_of(cube[found], neighbour, unassigned=cube[~found])
    choices = plan(scene, [t]).choices
    assert all(c.checks["tip_z_m"] > 0.025 for c in choices)


# ---------------------------------------------------------------- stacks
@pytest.mark.parametrize("support_side_m", [0.12, 0.05])
def test_the_top_of_a_stack_is_grasped_above_its_support(support_side_m):
    """A 30 mm cube on a 40 mm tall support: wider than the opening (its top lies under
    the pads) or narrower (it lies between the jaws under the cube). Either way the
    fingertips stay a clearance above the support's top, and the support itself, with
    the cube on it, has no feasible grasp."""
    support = box(support_side_m, support_side_m, 0.04)
    top = box(0.03, 0.03, 0.025, z0=0.04)
    scene, (s, t) = scene_of(support, top, scores=(0.9, 0.95))
    result = plan(scene, [t, s], selection="combined")  # sc_order would not plan s at all
    best = result.choices[0]
    assert best.instance_id == t.instance_id
    tip_z = best.T_base_tcp[2, 3] - GRIPPER.finger_depth_m / 2
    assert tip_z >= 0.04 + GRIPPER.clearance_m - 1e-9
    assert best.checks["depth_set_by"] in ("pads", "between")
    assert best.checks["contact_depth_m"] >= PARAMS.grasp_min_contact_m
    assert all(c.instance_id == t.instance_id for c in result.choices)
    rejected = {r["instance"]: r for r in result.rejected()}
    assert s.instance_id in rejected and "instance 1" in rejected[s.instance_id]["reason"]
    # ... while the scene-blind grasp went down past the support's top
    old = grasp_pose(top, top.mean(axis=0), TABLE, max_opening_m=GRIPPER.opening_m,
                     finger_depth_m=GRIPPER.finger_depth_m)
    assert old.T_base_tcp[2, 3] - GRIPPER.finger_depth_m / 2 < 0.04


def test_a_merged_stack_keeps_the_tips_above_the_wide_part():
    """The detector merged a cube and the wider block under it into one instance: the
    target's own points under the pads keep the tips above the wide part."""
    merged = np.concatenate([box(0.12, 0.12, 0.04), box(0.03, 0.03, 0.025, z0=0.04)])
    scene, (m,) = scene_of(merged)
    best = plan(scene, [m]).choices[0]
    assert best.T_base_tcp[2, 3] - GRIPPER.finger_depth_m / 2 >= 0.04 + GRIPPER.clearance_m - 1e-9


# ---------------------------------------------------------------- antipodality, width
def wedge(length: float = 0.04, width: float = 0.04, height: float = 0.02) -> np.ndarray:
    """A wedge seen from above: only its slope is visible, rising along +x from the table
    at x = −length/2 to `height` at +length/2 (26.6° for the defaults); its vertical back
    and end faces are hidden from a camera above."""
    gx, gy = np.meshgrid(_grid(-length / 2, length / 2), _grid(-width / 2, width / 2))
    z = height * (gx + length / 2) / length
    pts = np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)
    return pts[pts[:, 2] > 0.0]


def test_the_antipodal_check_refuses_jaws_closing_across_one_sloped_face():
    """The single-face case: the jaws closing along x meet only the wedge's slope — its
    low edge under one pad, whose normal is 63° off the closing axis (outside any friction
    cone: the jaws would squeeze the wedge out), and its high edge under the other.
    Closing along y meets the slope's two straight side edges (a vertical wall each seen
    from above): antipodal, and chosen."""
    w = wedge()
    scene, (t,) = scene_of(w)
    result = plan(scene, [t])
    g = result.plans[0].grasps
    along_x = (np.abs(np.degrees(g.yaw)) < 1.0) & np.all(g.offset == 0, axis=1)
    assert np.any(along_x) and np.all(g.reason[along_x] == NOT_ANTIPODAL)
    assert np.all(np.degrees(g.angles[along_x, 0]) > 50.0)  # the −x side: the slope itself
    best = result.choices[0]
    assert _jaw_gap_deg(best.yaw_rad, math.pi / 2) < 20.0
    assert max(best.checks["antipodal_deg"]) <= PARAMS.grasp_friction_deg


def test_a_box_seen_only_from_above_is_antipodal():
    """No side face in view (a camera straight above): the top face's rim stands in for
    vertical walls, so the grasp is not refused for the missing sides (the hidden-support
    bound, which such a box also meets, is off here: next test)."""
    from dataclasses import replace

    top_only = box(0.03, 0.05, 0.03, sides=False)
    scene, (t,) = scene_of(top_only)
    best = plan_grasps(scene, [t], TABLE, GRIPPER,
                       replace(PARAMS, grasp_hidden_support_m=1.0)).choices[0]
    assert max(best.checks["antipodal_deg"]) < 5.0


def test_an_object_that_does_not_visibly_reach_the_table_is_held_above_its_lowest_point():
    """A 60 x 60 x 25 mm box resting on a 30 mm cube that it hides completely: seen from
    above it floats 30 mm over the table. The pads' middle stays at its lowest visible
    points (tips half a pad lower: a lying can is held across its equator), so the pads
    hold the box's whole seen height and pass beside the smaller hidden cube; an object
    whose sides reach down to the table is held with the whole pad on it."""
    floating = box(0.06, 0.06, 0.025, z0=0.03)
    scene, (t,) = scene_of(floating)
    best = plan(scene, [t]).choices[0]
    pad = GRIPPER.finger_depth_m
    assert 0.03 - pad / 2 - 1e-9 <= best.checks["tip_z_m"] < 0.03 - pad / 4
    scene, (t,) = scene_of(box(0.06, 0.06, 0.055))
    checks = plan(scene, [t]).choices[0].checks
    assert checks["depth_set_by"] == "mid-height" and checks["tip_z_m"] < 0.015


def test_a_tall_object_is_held_near_its_middle_not_by_its_top():
    """A bottle-like target (a 60 mm body 110 mm tall under a 26 mm neck to 170 mm): the
    pads go as deep as the palm over its top allows, not one pad below the top (its neck:
    MuJoCo drops a bottle held there on the way to the bin)."""
    bottle = np.concatenate([box(0.06, 0.06, 0.11), box(0.026, 0.026, 0.06, z0=0.11)])
    scene, (t,) = scene_of(bottle)
    checks = plan(scene, [t]).choices[0].checks
    palm_floor = 0.17 + GRIPPER.clearance_m - GRIPPER.finger_length_m
    assert checks["depth_set_by"] == "palm"
    assert palm_floor - 1e-9 <= checks["tip_z_m"] < 0.17 - GRIPPER.finger_depth_m - 0.01


def test_the_pad_overlaps_are_the_fallback_where_no_mid_height_grasp_is_feasible():
    """A 30 mm post 60 mm tall on a round 88 mm base 20 mm tall (one instance): pads at
    the mid-height would close on the base, wider than the opening allows (95 mm less
    the 10 mm margin) at every yaw, so the grasp takes one pad overlap below the top."""
    r = np.sqrt(np.random.default_rng(0).uniform(0, 1, 1200)) * 0.044
    a = np.random.default_rng(1).uniform(-np.pi, np.pi, 1200)
    ring = np.linspace(-np.pi, np.pi, 56, endpoint=False)
    base = np.concatenate([np.column_stack([r * np.cos(a), r * np.sin(a), np.full(1200, 0.02)])]
                          + [np.column_stack([0.044 * np.cos(ring), 0.044 * np.sin(ring),
                                              np.full(56, z)]) for z in (0.005, 0.01, 0.015)])
    stepped = np.concatenate([base, box(0.03, 0.03, 0.06, z0=0.02)])
    scene, (t,) = scene_of(stepped)
    result = plan(scene, [t])
    best = result.choices[0]
    assert best.checks["depth_set_by"] == "pad overlap"
    assert best.width_m == pytest.approx(0.03, abs=0.006)
    assert "too wide for the opening" in result.plans[0].families


def test_width_beyond_the_opening_is_refused():
    """An 88 x 30 mm bar: closing across its 88 mm (more than the 95 mm opening less the
    10 mm margin) is refused as too wide, across its 30 mm it is fine; a 100 mm square
    plate fits no closing at all."""
    scene, (t,) = scene_of(box(0.088, 0.03, 0.03))
    g = plan(scene, [t]).plans[0].grasps
    along_x = (np.abs(np.degrees(g.yaw)) < 1.0) & np.all(g.offset == 0, axis=1)
    assert np.all(g.reason[along_x] == TOO_WIDE)
    assert np.all(g.width[along_x] > 0.085)
    best = plan(scene, [t]).choices[0]
    assert _jaw_gap_deg(best.yaw_rad, math.pi / 2) < 1.0 and best.width_m < 0.035

    scene, (plate,) = scene_of(box(0.1, 0.1, 0.02))
    result = plan(scene, [plate])
    assert result.choices == []
    (rej,) = result.rejected()
    assert rej["instance"] == 0 and "the target itself" in rej["reason"]


# ---------------------------------------------------------------- rim grasps
def cup(radius: float, height: float, wall: float, floor: float) -> np.ndarray:
    """Voxel-pitch points of an open-topped cup standing on the table, as a camera above
    sees it: the outer wall, the rim, the inner wall and the floor."""
    def ring(r: float, z: np.ndarray) -> np.ndarray:
        a = np.linspace(0.0, 2 * np.pi, max(int(2 * np.pi * r / PITCH), 8), endpoint=False)
        ga, gz = np.meshgrid(a, z)
        return np.stack([r * np.cos(ga.ravel()), r * np.sin(ga.ravel()), gz.ravel()], axis=1)

    floor_r = np.arange(0.0, radius - wall, PITCH)
    return np.concatenate([ring(radius, _grid(0.0, height)), ring(radius - wall / 2, [height]),
                           ring(radius - wall, _grid(floor, height))]
                          + [ring(r, [floor]) if r > 0 else [[0.0, 0.0, floor]] for r in floor_r])


def _pad_spans(c, gripper: GripperGeometry, centre_xy) -> list[tuple[float, float]]:
    """Both pads' extent across the jaws, as distances from `centre_xy`, of a candidate
    pre-shaped to c.preshape_width_m."""
    e_u = np.array([math.cos(c.yaw_rad), math.sin(c.yaw_rad)])
    u = float((c.T_base_tcp[:2, 3] - centre_xy) @ e_u)
    half, th = c.preshape_width_m / 2, gripper.finger_thickness_m
    return [(u + half, u + half + th), (u - half - th, u - half)]


def test_a_bowl_too_wide_for_the_opening_is_pinched_at_its_rim():
    """A 100 mm bowl (4 mm wall, 40 mm high) does not fit the 95 mm opening: every
    straddling grasp puts a pad on it. A gripper that can pre-shape its jaws pinches the
    wall instead: opened only to a wall slab plus clearances, one pad in the hollow (its
    column free down to above the floor), one just outside, the wall held on both sides."""
    from dataclasses import replace

    radius, wall, floor = 0.05, 0.004, 0.004
    scene, (t,) = scene_of(cup(radius, 0.04, wall, floor))
    assert plan(scene, [t]).choices == []  # fully open, nothing fits
    result = plan_grasps(scene, [t], TABLE, replace(GRIPPER, preshape=True), PARAMS)
    best = result.choices[0]
    assert best.checks["grasp"] == "rim" and best.checks["preshape_m"] == best.preshape_width_m
    assert GRIPPER.min_width_m < best.width_m < best.preshape_width_m < GRIPPER.opening_m
    inner, outer = sorted(_pad_spans(best, GRIPPER, np.zeros(2)), key=lambda s: abs(sum(s)))
    assert max(abs(inner[0]), abs(inner[1])) < radius - wall - GRIPPER.clearance_m  # in the hollow
    assert min(abs(outer[0]), abs(outer[1])) > radius  # outside the wall
    assert best.checks["tip_z_m"] > floor + GRIPPER.clearance_m
    assert best.checks["contact_depth_m"] >= PARAMS.grasp_min_contact_m
    assert max(best.checks["antipodal_deg"]) <= PARAMS.grasp_friction_deg
    assert all(c.preshape_width_m is not None for c in result.choices)
    # without the capability, or with rim grasps switched off, it is refused as before
    off = plan_grasps(scene, [t], TABLE, replace(GRIPPER, preshape=True),
                      replace(PARAMS, grasp_rim_slab_steps=0))
    assert off.choices == [] and not np.any(off.plans[0].grasps.rim)


def test_a_solid_object_too_wide_for_the_opening_gets_no_rim_grasp():
    """A 100 mm square plate has no hollow: every rim grasp's inner pad comes down on it."""
    from dataclasses import replace

    scene, (t,) = scene_of(box(0.1, 0.1, 0.02))
    result = plan_grasps(scene, [t], TABLE, replace(GRIPPER, preshape=True), PARAMS)
    assert result.choices == []
    grasps = result.plans[0].grasps
    assert np.any(grasps.rim) and np.all(grasps.reason[grasps.rim] == PADS)
    assert "rim grasp: pads hit the target itself (too wide there)" in result.plans[0].families


def test_a_rim_grasp_needs_the_target_beyond_its_inner_pad():
    """Half of the 100 mm bowl's wall seen (x < 0), its floor and other half not (a taller
    block stands there): a pinch closing along x would put the inner pad into space the
    target does not enclose, and is refused ("not a hollow"); pinches closing along y
    have the wall's other end beyond the inner pad and stay feasible."""
    from dataclasses import replace

    from perception.grasp_planner import NOT_HOLLOW

    bowl = cup(0.05, 0.04, 0.004, 0.004)
    half = bowl[(bowl[:, 0] < 0.0) & (bowl[:, 2] > 0.006)]
    scene, (t, _) = scene_of(half, box(0.05, 0.1, 0.06, cx=0.03))
    result = plan_grasps(scene, [t], TABLE, replace(GRIPPER, preshape=True), PARAMS)
    grasps = result.plans[0].grasps
    along_x = grasps.rim & (np.abs(np.cos(grasps.yaw)) > math.cos(math.radians(20)))
    assert np.any(along_x & (grasps.reason == NOT_HOLLOW))
    assert not np.any(along_x & grasps.feasible)
    assert all(abs(math.sin(c.yaw_rad)) > math.sin(math.radians(60)) for c in result.choices)
    assert ("rim grasp: no wall of the target beyond the inner pad (not a hollow)"
            in result.plans[0].families)


def test_rim_grasps_are_judged_only_where_no_straddling_grasp_is_feasible():
    from dataclasses import replace

    scene, (t,) = scene_of(box(0.025, 0.05, 0.03))
    result = plan_grasps(scene, [t], TABLE, replace(GRIPPER, preshape=True), PARAMS)
    assert not np.any(result.plans[0].grasps.rim)
    assert result.choices[0].checks["grasp"] == "straddle"
    assert result.choices[0].preshape_width_m is None


# ---------------------------------------------------------------- retries, reasons, choice
def test_a_failed_grasp_is_not_proposed_again():
    scene, (t,) = scene_of(box(0.025, 0.05, 0.03))
    first = plan(scene, [t]).choices[0]
    failed = [FailedGrasp(tuple(first.T_base_tcp[:2, 3]), first.yaw_rad)]
    again = plan(scene, [t], failed=failed)
    g = again.plans[0].grasps
    near = ((np.hypot(*(g.xy - first.T_base_tcp[:2, 3]).T) <= PARAMS.grasp_retry_radius_m)
            & (np.array([_jaw_gap_deg(y, first.yaw_rad) for y in g.yaw])
               <= PARAMS.grasp_retry_deg))
    assert np.any(near) and np.all(g.reason[near] == EXCLUDED)
    assert "tried before at this place and yaw, and failed" in again.plans[0].families
    for c in again.choices:  # nothing proposed is the failed grasp again
        assert (np.hypot(*(c.T_base_tcp[:2, 3] - first.T_base_tcp[:2, 3]))
                > PARAMS.grasp_retry_radius_m
                or _jaw_gap_deg(c.yaw_rad, first.yaw_rad) > PARAMS.grasp_retry_deg)
    second = again.choices[0]
    assert _jaw_gap_deg(second.yaw_rad, first.yaw_rad) > PARAMS.grasp_retry_deg  # another yaw
    # after both failed, a third still differs from both
    failed.append(FailedGrasp(tuple(second.T_base_tcp[:2, 3]), second.yaw_rad))
    third = plan(scene, [t], failed=failed).choices[0]
    assert min(_jaw_gap_deg(third.yaw_rad, f.yaw_rad) for f in failed) > PARAMS.grasp_retry_deg


def test_every_rejected_instance_has_a_reason_and_counts_per_family():
    support = box(0.12, 0.12, 0.04)
    top = box(0.03, 0.03, 0.025, z0=0.04)
    scene, (s, t) = scene_of(support, top)
    result = plan(scene, [s, t], selection="combined")
    (rej,) = result.rejected()
    assert rej["instance"] == s.instance_id
    n = len(result.plans[0].grasps)
    assert sum(rej["families"].values()) == n
    assert rej["reason"].startswith(("every candidate: ", "no feasible candidate of"))
    assert "yaws" in rej["reason"]
    assert all(isinstance(k, str) for k in rej["families"])
    json.dumps(result.rejected())  # goes to cycles.jsonl as it is
    json.dumps(result.choices[0].checks)


def test_sc_order_takes_the_highest_sc_and_combined_weighs_quality():
    """Two free blocks: A (SC 0.95) with a neighbour that leaves its pads little room,
    B (SC 0.90) alone. sc_order takes A (Alg. 1's order); combined ranks by SC × quality
    and so may take B, but every choice it makes is in that order."""
    a = box(0.025, 0.05, 0.03, cx=-0.08)
    crowd = box(0.025, 0.05, 0.06, cx=-0.08 + 0.0125 + 0.048 + 0.0125)
    b = box(0.025, 0.05, 0.03, cx=0.08)
    scene, (ia, ic, ib) = scene_of(a, crowd, b, scores=(0.95, 0.1, 0.90))
    sc = plan(scene, [ia, ib], selection="sc_order")
    assert sc.choices[0].instance_id == ia.instance_id
    assert sc.remaining == [ib]  # Alg. 1 stops looking once one instance can be grasped
    comb = plan(scene, [ia, ib], selection="combined")
    value = [{0: 0.95, 2: 0.90}[c.instance_id] * c.quality for c in comb.choices]
    assert value == sorted(value, reverse=True)
    assert {c.instance_id for c in comb.choices} == {ia.instance_id, ib.instance_id}


def test_bad_selection_and_params_are_refused():
    scene, insts = scene_of(box(0.025, 0.05, 0.03))
    with pytest.raises(InvalidInput):
        plan(scene, insts, selection="nearest")
    with pytest.raises(InvalidInput):
        plan_grasps(scene, insts, TABLE, GRIPPER, PerceptionParams(grasp_depth_steps=0))
    with pytest.raises(InvalidInput):
        GripperGeometry(0.095, 0.002, 0.04, 0.02, 0.008, 0.03, 0.13, 0.06, 0.003)  # fingers < pads


def test_scene_from_voxels_labels_each_voxel_with_its_instance():
    cloud = np.array([[0, 0, 0], [0, 0, 0.001], [1, 1, 1], [2, 2, 2], [5, 5, 5]], float)
    idx_crop = np.array([0, 1, 2, 3])  # point 4 lies outside the crop
    voxels = np.array([[0, 0, 0.0005], [1, 1, 1], [2, 2, 2]], float)
    voxel_of_point = np.array([0, 0, 1, 2])
    inst = [Instance(7, np.array([1, 4]), np.zeros(3), 0.9, 1.0, 1.0, 2),
            Instance(3, np.array([3]), np.zeros(3), 0.9, 1.0, 1.0, 1)]
    scene = scene_from_voxels(voxels, voxel_of_point, idx_crop, len(cloud), inst)
    assert scene.label.tolist() == [7, -1, 3]
    # a fragment (SC −1: fewer than N_θ points) is no object to plan around: unassigned
    inst[1].score = -1.0
    scene = scene_from_voxels(voxels, voxel_of_point, idx_crop, len(cloud), inst)
    assert scene.label.tolist() == [7, -1, -1]


def test_grasp_selection_is_a_perception_key_of_the_system_file():
    from cell.config import PerceptionCfg

    assert PerceptionCfg().grasp_selection == PARAMS.grasp_selection
    assert PerceptionCfg(grasp_selection="combined").grasp_selection == "combined"
    with pytest.raises(Exception, match="sc_order"):
        PerceptionCfg(grasp_selection="nearest")


def test_planning_a_crowded_scene_takes_tens_of_ms():
    """Six blocks and unassigned clutter on a 30 x 30 cm table patch (5 mm voxels)."""
    import time

    rng = np.random.default_rng(0)
    blocks = [box(0.025, 0.05, 0.03 + 0.01 * k, cx=x, cy=y)
              for k, (x, y) in enumerate(rng.uniform(-0.1, 0.1, (6, 2)))]
    scene, insts = scene_of(*blocks)
    plan(scene, insts, selection="combined")  # warm-up
    t0 = time.perf_counter()
    plan(scene, insts, selection="combined")
    assert (time.perf_counter() - t0) < 0.5  # ~40 ms here; generous for a loaded CI box


# ---------------------------------------------------------------- a whole cell
@pytest.mark.integration
def test_a_stacked_scene_is_cleared_by_planning_on_the_scene(tmp_path):
    """System I, scenario 2 (unseen shapes, stacked), seed 0: the scene-blind grasp
    cleared 1 of 5 objects in 5 attempts ("objects 1, 3 are all between the jaws"); with
    grasp planning on the observed scene the cell clears more (5 of 5 here). With the
    colour cue on, as when this was measured: without it the geometric twin refuses a
    stack that comes out as one instance (3 of 5; README, Whole cells)."""
    from cell.config import load_system
    from cell.runner import RunOptions, run_cell
    from cell.wiring import build_devices
    from tests.conftest import CONFIGS, with_perception

    cfg = with_perception(load_system(CONFIGS / "system1.yaml"), contact_colour_tol=0.05)
    devices = build_devices(cfg, sim=True, scenario=2, seed=0, speed_factor=math.inf)
    report = run_cell(cfg, devices, RunOptions(True, 2, 0, 40, math.inf), tmp_path)
    assert report["end_state"] == "done"
    assert report["objects_picked"] >= 4 > 1  # before: 1 of 5
    assert report["objects_picked"] == devices.sim.objects_placed
    cycles = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    picked = [c for c in cycles if c["outcome"] == "placed"]
    for c in picked:
        assert c["grasp"]["checks"]["contact_depth_m"] >= PARAMS.grasp_min_contact_m
        assert c["grasp"]["selection"] == cfg.system.perception.grasp_selection
        assert 0 < c["grasp_ms"] <= c["planning_ms"]
    assert any(r["reason"] for c in cycles for r in c["rejected"])  # the stacks' supports


@pytest.mark.integration
def test_a_failed_grasp_is_retried_at_another_yaw_before_the_spot_is_given_up(tmp_path):
    """Every object slips out of the jaws: each spot gets its max_attempts_per_spot tries,
    the second at a different grasp, then it is given up."""
    from cell.config import load_system
    from cell.runner import RunOptions, run_cell
    from cell.wiring import build_devices
    from tests.conftest import CONFIGS

    cfg = load_system(CONFIGS / "system1.yaml")
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    for obj in devices.sim.world.objects:
        obj.slippery = True
    report = run_cell(cfg, devices, RunOptions(True, 1, 0, 40, math.inf), tmp_path)
    limit = cfg.system.cell.max_attempts_per_spot
    assert report["objects_picked"] == 0 and report["attempts"] == limit * report["objects_total"]
    cycles = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    tries = [c["grasp"] for c in cycles if c["outcome"] == "slipped"]
    for i, g in enumerate(tries):
        for h in tries[:i]:
            same_place = math.dist(g["tcp_m"][:2], h["tcp_m"][:2]) <= PARAMS.grasp_retry_radius_m
            if same_place:
                assert _jaw_gap_deg(g["yaw_rad"], h["yaw_rad"]) > PARAMS.grasp_retry_deg


def test_a_block_cut_in_two_is_grasped_as_one_when_nothing_else_is_feasible():
    """A 25 mm cube seen as two 12.5 x 25 mm halves: every closing on one half holds the
    other between the jaws, so neither half alone has a feasible grasp; the pair fallback
    plans the two as one object, closes across the whole cube and names the partner."""
    left, right = box(0.0125, 0.025, 0.03, cx=-0.00625), box(0.0125, 0.025, 0.03, cx=0.00625)
    scene, (a, b) = scene_of(left, right)
    for alone in (plan(scene, [a]), plan(scene, [b])):  # the other half no candidate
        assert not alone.choices
        assert "between the jaws" in alone.rejected()[0]["reason"]
    result = plan(scene, [a, b])
    assert result.choices, result.rejected()
    best = result.choices[0]
    assert best.instance_id == a.instance_id and best.checks["pair_with"] == b.instance_id
    assert best.width_m == pytest.approx(0.025, abs=0.004)  # the whole cube between the pads
    assert "pairs" in result.timings_ms
