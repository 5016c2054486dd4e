"""Paper eq. 4 and the top-down grasp pose."""

from __future__ import annotations

import numpy as np
import pytest

from perception.errors import EmptyCloud, InvalidInput, NoGraspFound
from perception.grasp import edge_yaw, grasp_pose, grasp_yaw_eq4, normalize_yaw
from perception.types import TablePlane

TABLE = TablePlane.horizontal(0.0)
GRIPPER = dict(max_opening_m=0.085, finger_depth_m=0.04, clearance_m=0.003, width_margin_m=0.01)


def _rot_z(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def block_points(sx: float, sy: float, sz: float, yaw: float, centre_xy=(0.4, 0.1),
                 noise_m: float = 0.0, seed: int = 0, pitch_m: float = 0.001) -> np.ndarray:
    """Top face and the four sides of a box standing on z = 0, as a scanner would see
    them, rotated by `yaw` about z."""
    xs = np.linspace(-sx / 2, sx / 2, int(round(sx / pitch_m)) + 1)
    ys = np.linspace(-sy / 2, sy / 2, int(round(sy / pitch_m)) + 1)
    zs = np.linspace(0.0, sz, int(round(sz / pitch_m)) + 1)
    gx, gy = np.meshgrid(xs, ys)
    faces = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, sz)], axis=1)]
    for fixed, along, size in ((0, 1, sx), (1, 0, sy)):
        for sign in (-1, 1):
            a, z = np.meshgrid(ys if along == 1 else xs, zs)
            face = np.zeros((a.size, 3))
            face[:, fixed], face[:, along], face[:, 2] = sign * size / 2, a.ravel(), z.ravel()
            faces.append(face)
    p = np.concatenate(faces) @ _rot_z(yaw).T + [*centre_xy, 0.0]
    return p + np.random.default_rng(seed).normal(0.0, noise_m, p.shape)


def _same_line(a: float, b: float, tol: float) -> bool:
    """Two jaw directions agree modulo π."""
    return abs((a - b + np.pi / 2) % np.pi - np.pi / 2) < tol


# ---------------------------------------------------------------- eq. 4
def test_eq4_hand_computed_rectangle():
    # Corners: lowest (0, 0), rightmost (2, 1), topmost (1, 3), leftmost (−1, 2).
    # y_xmax − y_min = 1 − 0, x_ymax − x_min = 1 − (−1): θ = arctan(1/2), the lowest→rightmost edge.
    p_xy = np.array([[0.0, 0.0], [2.0, 1.0], [1.0, 3.0], [-1.0, 2.0]])
    assert grasp_yaw_eq4(p_xy) == pytest.approx(np.arctan(0.5))


@pytest.mark.parametrize("yaw_deg", [10.0, 30.0, 45.0, 60.0, 80.0, 120.0, 170.0])
def test_eq4_recovers_the_edge_direction_of_rotated_rectangles(yaw_deg):
    p_xy = block_points(0.050, 0.025, 0.025, np.deg2rad(yaw_deg))[:, :2]
    theta = grasp_yaw_eq4(p_xy)
    assert 0.0 <= theta <= np.pi / 2
    # Eq. 4 names one edge; a rectangle's edges repeat every 90°.
    assert np.rad2deg(theta) == pytest.approx(yaw_deg % 90.0, abs=1e-6)


def test_eq4_guards_against_zero_run():
    assert grasp_yaw_eq4(np.array([[0.3, 0.1]])) == 0.0  # one point: no edge
    # Axis-aligned square listed so the first x-max corner is the top one and the first
    # y-max corner the left one: x_ymax − x_min = 0, the edge is vertical.
    square = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    assert grasp_yaw_eq4(square) == pytest.approx(np.pi / 2)
    with pytest.raises(EmptyCloud):
        grasp_yaw_eq4(np.zeros((0, 2)))
    with pytest.raises(InvalidInput):
        grasp_yaw_eq4(np.array([[np.nan, 0.0]]))


def test_noisy_axis_aligned_block_falls_back_to_min_area_yaw():
    p_xy = block_points(0.050, 0.025, 0.025, 0.0, noise_m=0.001, seed=2)[:, :2]
    # Noise picks eq. 4's extreme points along a straight edge: its angle is arbitrary.
    assert not _same_line(grasp_yaw_eq4(p_xy), 0.0, np.deg2rad(5)) and not _same_line(
        grasp_yaw_eq4(p_xy), np.pi / 2, np.deg2rad(5))
    assert _same_line(edge_yaw(p_xy) * 2, 0.0, np.deg2rad(2))  # an edge: 0° or 90°


def test_yaw_normalisation_range():
    assert normalize_yaw(np.pi / 2) == pytest.approx(np.pi / 2)
    assert normalize_yaw(-np.pi / 2) == pytest.approx(np.pi / 2)
    assert normalize_yaw(3 * np.pi / 4) == pytest.approx(-np.pi / 4)
    assert normalize_yaw(-3 * np.pi / 4) == pytest.approx(np.pi / 4)


# ---------------------------------------------------------------- grasp pose
def test_block_rotated_30_degrees_is_gripped_across_its_25mm_side():
    pts = block_points(0.050, 0.025, 0.025, np.deg2rad(30), noise_m=0.0005)
    g = grasp_pose(pts, pts.mean(axis=0), TABLE, instance_id=7, **GRIPPER)
    assert g.instance_id == 7
    assert g.width_m == pytest.approx(0.025, abs=0.002)
    assert _same_line(g.yaw_rad, np.deg2rad(120), np.deg2rad(1))
    assert -np.pi / 2 < g.yaw_rad <= np.pi / 2
    R = g.T_base_tcp[:3, :3]
    np.testing.assert_allclose(R, _rot_z(g.yaw_rad) @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # tool z straight down
    np.testing.assert_allclose(R[:, 0], [np.cos(g.yaw_rad), np.sin(g.yaw_rad), 0], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(g.T_base_tcp[:2, 3], [0.4, 0.1], atol=0.001)
    # 25 mm block, 40 mm pads: the fingertips stop 3 mm above the table.
    assert g.T_base_tcp[2, 3] == pytest.approx(0.02 + 0.003)
    assert g.top_z_m == pytest.approx(0.025, abs=0.002)


def test_tall_block_is_gripped_just_below_its_top():
    pts = block_points(0.025, 0.025, 0.080, 0.0)
    g = grasp_pose(pts, pts.mean(axis=0), TABLE, **GRIPPER)
    assert g.T_base_tcp[2, 3] == pytest.approx(0.080 - 0.02 - 0.003)


def test_fingertips_respect_a_raised_table():
    pts = block_points(0.050, 0.025, 0.025, 0.3) + [0.0, 0.0, 0.01]
    g = grasp_pose(pts, pts.mean(axis=0), TablePlane.horizontal(0.01), **GRIPPER)
    assert g.T_base_tcp[2, 3] == pytest.approx(0.01 + 0.02 + 0.003)


def test_jaws_centre_on_the_extent_not_on_a_biased_mean():
    pts = block_points(0.050, 0.025, 0.025, 0.0, centre_xy=(0.4, 0.0))
    # A camera that sees one long side much better: the mean shifts towards +y.
    extra = pts[np.isclose(pts[:, 1], 0.0125)]
    biased = np.concatenate([pts, extra, extra, extra])
    assert biased.mean(axis=0)[1] > 0.003
    g = grasp_pose(biased, biased.mean(axis=0), TABLE, **GRIPPER)
    assert _same_line(g.yaw_rad, np.pi / 2, np.deg2rad(1))  # closing along y
    assert g.T_base_tcp[1, 3] == pytest.approx(0.0, abs=0.0005)


def test_round_object_is_gripped_across_its_diameter():
    a = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.stack([0.3 + 0.02 * np.cos(a), -0.1 + 0.02 * np.sin(a), np.full(a.size, 0.04)], 1)
    g = grasp_pose(ring, ring.mean(axis=0), TABLE, **GRIPPER)
    assert g.width_m == pytest.approx(0.04, abs=0.001)
    np.testing.assert_allclose(g.T_base_tcp[:2, 3], [0.3, -0.1], atol=0.001)


def test_too_wide_object_raises_no_grasp_found_with_its_width():
    pts = block_points(0.120, 0.100, 0.030, 0.2)
    with pytest.raises(NoGraspFound) as err:
        grasp_pose(pts, pts.mean(axis=0), TABLE, instance_id=3, **GRIPPER)
    assert err.value.width_m == pytest.approx(0.100, abs=0.002)
    assert err.value.max_width_m == pytest.approx(0.075)
    assert "instance 3" in str(err.value)


def test_object_fitting_only_within_the_margin_is_refused():
    pts = block_points(0.080, 0.080, 0.030, 0.0)  # 80 mm < 85 mm opening, > 75 mm allowed
    with pytest.raises(NoGraspFound):
        grasp_pose(pts, pts.mean(axis=0), TABLE, **GRIPPER)


def test_bad_grasp_inputs_raise():
    with pytest.raises(EmptyCloud):
        grasp_pose(np.zeros((0, 3)), np.zeros(3), TABLE, **GRIPPER)
    with pytest.raises(InvalidInput):
        grasp_pose(np.full((5, 3), np.nan), np.zeros(3), TABLE, **GRIPPER)
    with pytest.raises(InvalidInput, match="geometry"):
        grasp_pose(np.ones((5, 3)), np.ones(3), TABLE, max_opening_m=0.0, finger_depth_m=0.04)
