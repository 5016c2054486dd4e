"""Deprojection (eq. 3), ScoreNet‡ (eq. 5), Alg. 1 order and the baseline detector.

Scenes are ray-cast here from boxes on a tilted table (no dependency on the camera twin),
then given D455-like noise: 2 mm depth noise, 1 mm quantisation, 1 % holes."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import pytest

from perception.baseline import BaselineDetector, voxel_downsample
from perception.deproject import camera_to_base, depth_to_points_cam, frame_to_cloud, veil_pixels
from perception.errors import EmptyCloud, InvalidInput, PlaneNotFound
from perception.scoring import grasp_order, height_score, nothing_to_grasp, scorenet_ddagger
from perception.types import Instance, PerceptionParams, PointCloud, TablePlane

PARAMS = PerceptionParams()
# System I's hand-eye calibration: camera 0.8 m above the table, looking down.
R_BASE_CAM = np.array([[0.014035, -0.999878, 0.006834],
                       [-0.999847, -0.013962, 0.010568],
                       [-0.010472, -0.006981, -0.999921]])
T_BASE_CAM = np.eye(4)
T_BASE_CAM[:3, :3] = R_BASE_CAM
T_BASE_CAM[:3, 3] = [0.475, 0.0, 0.80]
K_D455 = np.array([[640.0, 0.0, 639.5], [0.0, 640.0, 359.5], [0.0, 0.0, 1.0]])
K_PRO_L = np.array([[1750.0, 0.0, 811.5], [0.0, 1750.0, 619.5], [0.0, 0.0, 1.0]])
WS_MIN = np.array([0.15, -0.60, -0.05])
WS_MAX = np.array([0.75, 0.40, 0.40])
TILT = np.deg2rad(0.5)
TABLE = TablePlane(np.array([np.sin(TILT) * np.cos(0.5), np.sin(TILT) * np.sin(0.5),
                             np.cos(TILT)]), 0.0)
TABLE = TablePlane(TABLE.normal, float(TABLE.normal @ [0.45, 0.0, 0.004]))  # 4 mm above z=0


@dataclass(frozen=True)
class Box:
    x: float
    y: float
    sx: float
    sy: float
    sz: float
    yaw: float


FIVE_BOXES = [Box(0.30, -0.30, 0.050, 0.025, 0.025, 0.3),
              Box(0.55, -0.25, 0.025, 0.025, 0.025, 0.0),
              Box(0.40, 0.05, 0.075, 0.025, 0.025, 1.2),
              Box(0.62, 0.20, 0.050, 0.050, 0.025, -0.7),
              Box(0.25, 0.25, 0.050, 0.025, 0.050, 2.0)]
OUTSIDE_BOX = Box(0.45, 0.55, 0.050, 0.050, 0.050, 0.0)  # y beyond WS_MAX
FRAGMENT = Box(0.50, -0.45, 0.008, 0.008, 0.008, 0.0)  # ~36 pixels < N_θ = 60


def _rot_z(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def render(boxes: list[Box], K: np.ndarray, width: int, height: int, seed: int = 0,
           noisy: bool = True, sigma_m: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Depth image (metres) of the boxes on TABLE seen from T_BASE_CAM, and the id of what
    each pixel sees (−1 table, k box k)."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    d_cam = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1],
                      np.ones(u.size)], axis=1)
    d_base, o = d_cam @ R_BASE_CAM.T, T_BASE_CAM[:3, 3]
    depth = (TABLE.offset_m - TABLE.normal @ o) / (d_base @ TABLE.normal)  # ray t = z_cam
    table_xy = o[:2] + depth[:, None] * d_base[:, :2]
    hit = np.full(u.size, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, b in enumerate(boxes):
            # Only rays that meet the table near the box can hit it (0.8 m high camera,
            # rays within 45° of vertical: parallax ≤ box height).
            reach = np.hypot(b.sx, b.sy) / 2 + b.sz
            near = np.flatnonzero(np.hypot(*(table_xy - [b.x, b.y]).T) < reach)
            Rb = _rot_z(b.yaw)
            centre = np.array([b.x, b.y, TABLE.z_at(b.x, b.y) + b.sz / 2])
            o_b, d_b = Rb.T @ (o - centre), d_base[near] @ Rb
            half = np.array([b.sx, b.sy, b.sz]) / 2
            t1, t2 = (-half - o_b) / d_b, (half - o_b) / d_b
            t_near = np.nanmax(np.minimum(t1, t2), axis=1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=1)
            closer = (t_near <= t_far) & (t_near > 0) & (t_near < depth[near])
            depth[near[closer]], hit[near[closer]] = t_near[closer], k
    if noisy:
        rng = np.random.default_rng(seed)
        depth = np.round((depth + rng.normal(0.0, sigma_m, depth.shape)) / 0.001) * 0.001
        holes = np.repeat(np.repeat(rng.random((height // 4 + 1, width // 4 + 1)) < 0.01, 4, 0),
                          4, 1)[:height, :width]
        depth[holes.ravel()] = 0.0
    return depth.reshape(height, width).astype(np.float32), hit.reshape(height, width)


@dataclass
class Scene:
    cloud: PointCloud
    hit_of_point: np.ndarray
    truth_centres: list[np.ndarray]
    instances: list[Instance]
    detector: BaselineDetector


@pytest.fixture(scope="module")
def scene() -> Scene:
    boxes = FIVE_BOXES + [OUTSIDE_BOX, FRAGMENT]
    depth, hit = render(boxes, K_D455, 1280, 720)
    p_cam, pix = depth_to_points_cam(depth, K_D455)
    cloud = PointCloud(camera_to_base(p_cam, R_BASE_CAM, T_BASE_CAM[:3, 3]))
    detector = BaselineDetector(PARAMS)
    return Scene(cloud, hit.ravel()[pix], truth_centres(boxes[:5], K_D455, 1280, 720),
                 detector.detect(cloud, WS_MIN, WS_MAX), detector)


def truth_centres(boxes: list[Box], K: np.ndarray, width: int, height: int) -> list[np.ndarray]:
    """C_i the camera can see: mean of each box's noise-free visible surface above the
    table band (the side facing the camera pulls it off the box axis)."""
    clean, hit = render(boxes, K, width, height, noisy=False)
    p_cam, pix = depth_to_points_cam(clean, K)
    p = camera_to_base(p_cam, R_BASE_CAM, T_BASE_CAM[:3, 3])
    above = TABLE.height_above(p) > PARAMS.plane_distance_m
    return [p[(hit.ravel()[pix] == k) & above].mean(axis=0) for k in range(len(boxes))]


def _graspable(instances: list[Instance]) -> list[Instance]:
    return [i for i in instances if i.score >= 0]


# ---------------------------------------------------------------- deprojection, eq. 3
def test_deprojection_round_trip_recovers_camera_points():
    rng = np.random.default_rng(1)
    u, v = rng.integers(0, 1280, 50), rng.integers(0, 720, 50)
    z = rng.uniform(0.5, 1.5, 50)
    depth = np.zeros((720, 1280))
    depth[v, u] = z
    depth[0, 0] = np.nan  # no return: skipped
    p_cam, pix = depth_to_points_cam(depth, K_D455)
    assert len(p_cam) == len(np.unique(v * 1280 + u))
    # Projecting the recovered points with K lands on their pixels at their depth.
    uvw = p_cam @ K_D455.T
    np.testing.assert_allclose(uvw[:, 0] / uvw[:, 2], pix % 1280, atol=1e-9)
    np.testing.assert_allclose(uvw[:, 1] / uvw[:, 2], pix // 1280, atol=1e-9)
    np.testing.assert_allclose(p_cam[:, 2], depth.ravel()[pix])


def test_deprojection_rejects_negative_depth_and_bad_K():
    with pytest.raises(InvalidInput, match="negative"):
        depth_to_points_cam(-np.ones((4, 4)), K_D455)
    with pytest.raises(InvalidInput, match="3×3"):
        depth_to_points_cam(np.ones((4, 4)), np.eye(2))


def test_eq3_column_form_with_nontrivial_rotation_and_translation():
    R = _rot_z(0.4) @ np.array([[1, 0, 0], [0, np.cos(2.0), -np.sin(2.0)],
                                [0, np.sin(2.0), np.cos(2.0)]])
    T = np.array([0.3, -0.2, 0.9])
    p_cam = np.array([[0.0, 0.0, 1.0], [0.1, -0.05, 0.7]])
    p_base = camera_to_base(p_cam, R, T)
    np.testing.assert_allclose(p_base[1], R @ p_cam[1] + T)
    # The paper's row form Cr = C·R' + T holds with R' = Rᵀ of our column rotation.
    np.testing.assert_allclose(p_base, p_cam @ R.T + T)
    assert not np.allclose(p_base, p_cam @ R + T)
    with pytest.raises(InvalidInput, match="rotation"):
        camera_to_base(p_cam, 2 * R, T)


def test_frame_to_cloud_keeps_colour_of_valid_pixels():
    depth = np.zeros((3, 4), dtype=np.float32)
    depth[1, 2] = 0.8
    color = np.zeros((3, 4, 3), dtype=np.uint8)
    color[1, 2] = (10, 20, 30)
    cloud = frame_to_cloud(depth, K_D455, T_BASE_CAM, color)
    assert cloud.rgb.tolist() == [[10, 20, 30]]
    np.testing.assert_allclose(cloud.p_base[0], T_BASE_CAM[:3, :3] @ [
        (2 - 639.5) * 0.8 / 640, (1 - 359.5) * 0.8 / 640, 0.8] + T_BASE_CAM[:3, 3], atol=1e-6)


def _step_with_veil() -> tuple[np.ndarray, np.ndarray]:
    """A D455 depth image: table at 0.80 m, a block's top at 0.75 m on columns ≥ 60, and
    between them (columns 58–59) two mixed pixels per row at 0.77 and 0.78 m; the true
    mask of those mixed pixels."""
    depth = np.full((40, 120), 0.80, dtype=np.float32)
    depth[:, 60:] = 0.75
    depth[:, 58], depth[:, 59] = 0.78, 0.77
    mixed = np.zeros(depth.shape, dtype=bool)
    mixed[:, 58:60] = True
    return depth, mixed


def test_veil_pixels_mark_mixed_depths_at_an_edge_and_nothing_on_smooth_surfaces():
    depth, mixed = _step_with_veil()
    veil = veil_pixels(depth, K_D455, np.radians(10), 0.005)
    # the mixed pixels and nothing else: the last true pixel on either side stays
    assert np.array_equal(veil, mixed)
    # a plane tilted 60° from the image plane (steep, yet 30° off the rays) carries no
    # veil; 1 mm of noise on a flat one (the D455 twin's at 0.8 m) a few specks at most
    u = np.arange(120, dtype=np.float32)
    slope = np.tile(0.8 + u * (0.8 / 640) * np.tan(np.radians(60)), (40, 1))
    assert not veil_pixels(slope, K_D455, np.radians(10), 0.005).any()
    noisy = 0.8 + 0.001 * np.random.default_rng(0).standard_normal((40, 120)).astype(np.float32)
    assert veil_pixels(noisy, K_D455, np.radians(10), 0.005).mean() < 0.005
    # holes beside a veil (a stereo camera's edge dropouts) leave it marked: the far
    # side's last column without returns, the mixed pixels are still found, nothing else
    holed = depth.copy()
    holed[:, 57] = 0.0
    assert np.array_equal(veil_pixels(holed, K_D455, np.radians(10), 0.005), mixed)
    # a pixel without a return is never on a veil, nor its neighbours through it
    depth[:, 58:60] = 0.0
    assert not veil_pixels(depth, K_D455, np.radians(10), 0.005).any()


def test_frame_to_cloud_drops_veil_pixels_only_when_asked():
    depth, mixed = _step_with_veil()
    assert len(frame_to_cloud(depth, K_D455, T_BASE_CAM).p_base) == depth.size
    cloud = frame_to_cloud(depth, K_D455, T_BASE_CAM, veil_angle_deg=10, veil_min_jump_m=0.005)
    assert len(cloud.p_base) == depth.size - 2 * depth.shape[0]
    assert not np.isin(cloud.pixel_index, np.flatnonzero(mixed)).any()


def test_deprojection_of_two_megapixels_is_fast():
    depth = np.full((1240, 1624), 0.8, dtype=np.float32)
    elapsed = []
    for _ in range(5):  # best of five: the CPU is shared with other jobs
        t0 = time.perf_counter()
        cloud = frame_to_cloud(depth, K_PRO_L, T_BASE_CAM)
        elapsed.append(time.perf_counter() - t0)
    assert len(cloud.p_base) == 1240 * 1624
    assert min(elapsed) < 0.4, f"{min(elapsed):.3f} s (target 0.2 s; 2× slack for load)"


# ---------------------------------------------------------------- eq. 5 and Alg. 1
def test_height_score_normalises_and_clips():
    table = TablePlane.horizontal(0.01)
    assert height_score(np.array([[0, 0, 0.025], [1, 1, 0.035]]), table, 0.03) == pytest.approx(
        0.02 / 0.03)
    assert height_score(np.array([[0, 0, 0.2]]), table, 0.03) == 1.0
    assert height_score(np.array([[0, 0, 0.0]]), table, 0.03) == 0.0
    with pytest.raises(EmptyCloud):
        height_score(np.zeros((0, 3)), table, 0.03)


def test_scorenet_ddagger_weights_and_point_threshold():
    assert scorenet_ddagger(100, 0.8, 0.5, n_theta=60, alpha=0.3) == pytest.approx(
        0.3 * 0.8 + 0.7 * 0.5)
    assert scorenet_ddagger(60, 1.0, 1.0, n_theta=60, alpha=0.3) == pytest.approx(1.0)
    assert scorenet_ddagger(59, 1.0, 1.0, n_theta=60, alpha=0.3) == -1.0
    with pytest.raises(InvalidInput, match="alpha"):
        scorenet_ddagger(100, 0.5, 0.5, n_theta=60, alpha=1.5)


def _inst(i: int, score: float) -> Instance:
    return Instance(i, np.arange(3), np.zeros(3), score, 1.0, 0.5, 3)


def test_grasp_order_sorts_and_stops_below_c_theta():
    ranked = grasp_order([_inst(0, 0.6), _inst(1, -1.0), _inst(2, 0.9), _inst(3, 0.49)], 0.5)
    assert [i.instance_id for i in ranked] == [2, 0]
    assert grasp_order([_inst(0, 0.49), _inst(1, -1.0)], 0.5) == []  # max(SC) < C_θ: stop
    with pytest.raises(InvalidInput):
        grasp_order([_inst(1, -1.0)], -2.0)


def test_the_stop_reason_names_instances_the_side_cut_rule_took_out():
    plain = [_inst(0, 0.49), _inst(1, -1.0)]
    assert nothing_to_grasp(plain, 0.5) == "no instance scores >= C_theta=0.5"
    cut = plain + [dataclasses.replace(_inst(2, -1.0), cut_by_side=True)]
    assert nothing_to_grasp(cut, 0.5) == ("no instance scores >= C_theta=0.5 (1 instance(s) "
                                          "reach a side of the pick area and score -1: "
                                          "side_cut_voxels)")


# ---------------------------------------------------------------- baseline detector
@pytest.mark.parametrize("extent_m", [0.2, 50.0])  # dense-grid and sorting paths
def test_voxel_downsample_matches_brute_force_grouping(extent_m):
    p = np.random.default_rng(6).uniform(0.0, extent_m, (3000, 3))
    p[1000:2000] = p[:1000] + 1e-4  # shared voxels
    centroids, voxel_of_point, column_of_voxel = voxel_downsample(p, 0.05)
    keys = [tuple(k) for k in np.floor((p - p.min(axis=0)) / 0.05).astype(int)]
    for key in set(keys[:50]):
        members = [i for i, k in enumerate(keys) if k == key]
        assert len(set(voxel_of_point[members])) == 1
        np.testing.assert_allclose(centroids[voxel_of_point[members[0]]], p[members].mean(0))
    assert len(centroids) == len(set(keys))
    same_column = [i for i, k in enumerate(keys) if k[:2] == keys[0][:2]]
    assert len(set(column_of_voxel[voxel_of_point[same_column]])) == 1
    assert len(set(column_of_voxel)) == len({k[:2] for k in keys})


def test_detector_fits_the_tilted_offset_table(scene: Scene):
    plane = scene.detector.table_plane()
    tilt_error = np.degrees(np.arccos(np.clip(plane.normal @ TABLE.normal, -1, 1)))
    assert tilt_error < 0.05
    assert abs(plane.z_at(0.45, 0.0) - TABLE.z_at(0.45, 0.0)) < 0.001


def test_detector_finds_five_boxes_with_centres_within_3mm(scene: Scene):
    found = _graspable(scene.instances)
    assert len(found) == 5
    for inst in found:
        errors = [np.linalg.norm(inst.center_base - c) for c in scene.truth_centres]
        assert min(errors) < 0.003, f"instance {inst.instance_id}: {min(errors) * 1e3:.1f} mm"
    matched = {int(np.argmin([np.linalg.norm(i.center_base - c) for c in scene.truth_centres]))
               for i in found}
    assert matched == set(range(5))


def test_instance_point_idx_indexes_the_input_cloud(scene: Scene):
    for inst in _graspable(scene.instances):
        pts = scene.cloud.p_base[inst.point_idx]
        np.testing.assert_allclose(inst.center_base, pts.mean(axis=0))
        assert inst.n_points == len(inst.point_idx)
        seen_box = np.bincount(scene.hit_of_point[inst.point_idx] + 1).argmax() - 1
        purity = np.mean(scene.hit_of_point[inst.point_idx] == seen_box)
        assert seen_box >= 0 and purity > 0.99
        assert np.all(TABLE.height_above(pts) > PARAMS.plane_distance_m - 0.001)


def test_box_outside_the_workspace_is_ignored(scene: Scene):
    outside = np.array([OUTSIDE_BOX.x, OUTSIDE_BOX.y])
    assert np.any(scene.hit_of_point == 5)  # the camera does see it
    assert all(np.linalg.norm(i.center_base[:2] - outside) > 0.05 for i in scene.instances)


def test_fragment_below_n_theta_is_kept_with_score_minus_one(scene: Scene):
    frag = [i for i in scene.instances
            if np.linalg.norm(i.center_base[:2] - [FRAGMENT.x, FRAGMENT.y]) < 0.01]
    assert len(frag) == 1 and frag[0].n_points < PARAMS.n_theta and frag[0].score == -1.0
    assert frag[0] not in grasp_order(scene.instances, PARAMS.c_theta)


def test_taller_box_scores_higher(scene: Scene):
    by_box = {int(np.argmin([np.linalg.norm(i.center_base - c) for c in scene.truth_centres])): i
              for i in _graspable(scene.instances)}
    assert by_box[4].score > by_box[0].score  # 50 mm tall beats 25 mm (eq. 5's H_m)
    assert all(i.s_f == 1.0 for i in by_box.values())


def test_detector_tolerates_3mm_depth_noise():
    K_half = K_D455 * [[0.5], [0.5], [1]]
    depth, _ = render(FIVE_BOXES, K_half, 640, 360, seed=7, sigma_m=0.003)
    found = _graspable(BaselineDetector(PARAMS).detect(frame_to_cloud(depth, K_half, T_BASE_CAM),
                                                       WS_MIN, WS_MAX))
    assert len(found) == 5
    truth = truth_centres(FIVE_BOXES, K_half, 640, 360)
    for inst in found:
        assert min(np.linalg.norm(inst.center_base - c) for c in truth) < 0.003


def test_touching_boxes_merge_into_one_instance():
    """Documented limitation: a gap below cluster_radius_m joins two objects."""
    pair = [Box(0.40, 0.0, 0.050, 0.025, 0.025, 0.0), Box(0.40, 0.027, 0.050, 0.025, 0.025, 0.0)]
    depth, _ = render(pair, K_D455, 1280, 720, seed=3)
    cloud = frame_to_cloud(depth, K_D455, T_BASE_CAM)
    found = _graspable(BaselineDetector(PARAMS).detect(cloud, WS_MIN, WS_MAX))
    assert len(found) == 1
    assert found[0].center_base[1] == pytest.approx(0.0135, abs=0.003)


def test_table_only_scene_has_no_instances():
    K_half = K_D455 * [[0.5], [0.5], [1]]
    depth, _ = render([], K_half, 640, 360, seed=4)
    cloud = frame_to_cloud(depth, K_half, T_BASE_CAM)
    assert _graspable(BaselineDetector(PARAMS).detect(cloud, WS_MIN, WS_MAX)) == []


def test_detector_rejects_bad_clouds():
    det = BaselineDetector(PARAMS)
    with pytest.raises(EmptyCloud):
        det.detect(PointCloud(np.zeros((0, 3))), WS_MIN, WS_MAX)
    with pytest.raises(InvalidInput, match="NaN"):
        det.detect(PointCloud(np.full((100, 3), np.nan)), WS_MIN, WS_MAX)
    with pytest.raises(InvalidInput, match=r"\(N, 3\)"):
        det.detect(PointCloud(np.zeros((100, 2))), WS_MIN, WS_MAX)
    with pytest.raises(EmptyCloud, match="workspace"):
        det.detect(PointCloud(np.full((100, 3), 5.0)), WS_MIN, WS_MAX)
    with pytest.raises(PlaneNotFound):  # a vertical wall is no table
        y, z = np.meshgrid(np.linspace(-0.1, 0.1, 20), np.linspace(0.0, 0.2, 20))
        det.detect(PointCloud(np.stack([np.full(400, 0.4), y.ravel(), z.ravel()], axis=1)),
                   WS_MIN, WS_MAX)
    with pytest.raises(PlaneNotFound, match="detect"):
        BaselineDetector(PARAMS).table_plane()


def test_detector_on_two_million_points_is_fast():
    depth, _ = render(FIVE_BOXES, K_PRO_L, 1624, 1240, seed=5)
    cloud = frame_to_cloud(depth, K_PRO_L, T_BASE_CAM)
    assert len(cloud.p_base) > 1.9e6
    det = BaselineDetector(PARAMS)
    t0 = time.perf_counter()
    found = _graspable(det.detect(cloud, WS_MIN, WS_MAX))
    elapsed = time.perf_counter() - t0
    assert len(found) >= 4  # the PRO L's narrower view may cut off a corner box
    assert elapsed < 3.0, f"{elapsed:.2f} s (target 1.5 s; 2× slack for a shared CPU)"
