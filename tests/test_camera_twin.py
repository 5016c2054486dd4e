"""Camera twin: pinhole projection through the hand-eye pose, per-model depth noise,
labels, colour, and scene updates."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from cell.config import load_system
from cell.wiring import T_base_cam_of, camera_spec_of
from hal import registry
from hal.base import CameraIntrinsics
from hal.errors import NotConnected
from hal.specs import CameraSpec, DepthNoise
from simulators.camera_twin import SimCamera, edge_pixels
from simulators.context import SimContext
from simulators.scenarios import make_world

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _system(n: int) -> tuple[CameraSpec, np.ndarray]:
    cfg = load_system(CONFIGS / f"system{n}.yaml")
    return camera_spec_of(cfg), T_base_cam_of(cfg)


def _scaled(spec: CameraSpec, factor: int) -> CameraSpec:
    """The same camera binned factor × factor (keeps test captures small)."""
    K = spec.intrinsics
    small = CameraIntrinsics(K.width_px // factor, K.height_px // factor, K.fx / factor, K.fy / factor,
                             (K.cx + 0.5) / factor - 0.5, (K.cy + 0.5) / factor - 0.5)
    return dataclasses.replace(spec, intrinsics=small)


def _camera(spec: CameraSpec, T_base_cam: np.ndarray, sim: SimContext, **options) -> SimCamera:
    cam = SimCamera(spec, T_base_cam, options, sim)
    cam.connect()
    return cam


def _noise_free(spec: CameraSpec) -> CameraSpec:
    return dataclasses.replace(spec, noise=DepthNoise())


def _back_project(depth_m: np.ndarray, spec: CameraSpec, T_base_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) base-frame points of the pinhole model (pixel centres at integer u, v)."""
    K = spec.intrinsics
    v, u = np.mgrid[0:K.height_px, 0:K.width_px]
    p_cam = np.stack([(u - K.cx) / K.fx * depth_m, (v - K.cy) / K.fy * depth_m, depth_m], axis=-1)
    return p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


def _distance_to_surface(p_base: np.ndarray, obj) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(obj.vertices_base().astype(np.float32)),
                        o3d.core.Tensor(obj.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(p_base.astype(np.float32))).numpy()


def _in_object_frame(p_base: np.ndarray, T_base_obj: np.ndarray) -> np.ndarray:
    T_obj_base = np.linalg.inv(T_base_obj)
    return p_base @ T_obj_base[:3, :3].T + T_obj_base[:3, 3]


@pytest.fixture(scope="module")
def world1():
    """Scenario 1 (apart blocks) shared read-only by tests that do not change it."""
    return make_world(1, 0)


def test_registered_as_the_sim_camera_driver():
    assert registry.driver_class("camera", "sim") is SimCamera


def test_capture_needs_connect(world1):
    spec, T = _system(1)
    cam = SimCamera(_scaled(spec, 8), T, {}, SimContext(world=world1))
    with pytest.raises(NotConnected):
        cam.capture()


@pytest.mark.parametrize("system", [1, 2])
def test_block_tops_and_table_back_project_to_their_known_heights(world1, system):
    spec, T_base_cam = _system(system)
    spec = _noise_free(_scaled(spec, 2))
    frame, labels = _camera(spec, T_base_cam, SimContext(world=world1)).capture_with_labels()
    assert frame.depth_m.shape == (spec.intrinsics.height_px, spec.intrinsics.width_px)
    assert frame.depth_m.dtype == np.float32
    p_base = _back_project(frame.depth_m, spec, T_base_cam)
    for obj in world1.objects:
        # every pixel that sees the block, side faces at grazing angles included,
        # back-projects onto its surface
        assert _distance_to_surface(p_base[labels == obj.obj_id], obj).max() < 1e-4
        p_obj = _in_object_frame(p_base[labels == obj.obj_id], obj.T_base_obj)
        half = np.abs(obj.vertices_obj[:, :2]).max(0)
        height = obj.vertices_obj[:, 2].max()
        on_top = np.all(np.abs(p_obj[:, :2]) < half - 0.002, axis=1)
        assert on_top.sum() > 20, obj.kind
        np.testing.assert_allclose(p_obj[on_top, 2], height, atol=1e-4)
        # the block's top centre projects onto a pixel that sees that block
        top_cam = np.linalg.inv(T_base_cam) @ obj.T_base_obj @ np.array([0, 0, height, 1.0])
        u, v = (spec.intrinsics.K @ top_cam[:3])[:2] / top_cam[2]
        assert labels[int(round(v)), int(round(u))] == obj.obj_id
    # table pixels in the pick area, corners of the view included, lie on the tilted plane
    table = (labels == -1) & (frame.depth_m > 0)
    p = p_base[table]
    p = p[(p[:, 0] > 0.2) & (p[:, 0] < 0.75) & (np.abs(p[:, 1]) < 0.25)]
    assert len(p) > 1000
    np.testing.assert_allclose((p - world1.table_point) @ world1.table_normal, 0.0, atol=2e-4)


def _clean_and_noisy(system: int, world, factor: int = 2):
    spec, T = _system(system)
    spec = _scaled(spec, factor)
    sim = SimContext(world=world, seed=3)
    clean, labels = _camera(_noise_free(spec), T, sim).capture_with_labels()
    noisy = _camera(spec, T, sim).capture()
    return spec, clean.depth_m.astype(np.float64), noisy.depth_m.astype(np.float64), labels


def test_ainstec_depth_is_dense_with_0_1_percent_error(world1):
    spec, clean, noisy, labels = _clean_and_noisy(1, world1)
    edges = edge_pixels(clean.astype(np.float32), 0.005)
    steady = (clean > 0) & ~ndimage.binary_dilation(edges, iterations=2)
    assert (noisy[steady] > 0).mean() > 0.999  # dense: no holes away from edges
    table = steady & (labels == -1) & (noisy > 0)
    rel = (noisy[table] - clean[table]) / clean[table]
    assert rel.std() == pytest.approx(spec.noise.relative_sigma, rel=0.05)
    assert abs(rel.mean()) < 1e-4


def test_d455_depth_is_quantised_holey_and_noisier_with_distance(world1):
    spec, clean, noisy, labels = _clean_and_noisy(2, world1)
    valid = noisy > 0
    mm = noisy[valid] / spec.noise.quantum_m
    np.testing.assert_allclose(mm, np.round(mm), atol=1e-3)  # whole millimetres
    edges = edge_pixels(clean.astype(np.float32), spec.noise.edge_jump_m)
    steady = (clean > 0) & ~ndimage.binary_dilation(edges, iterations=1)
    holes = steady & ~valid
    assert holes.mean() / steady.mean() == pytest.approx(spec.noise.hole_fraction, rel=0.35)
    blobs, n_blobs = ndimage.label(holes)
    assert n_blobs > 10 and holes.sum() / n_blobs > 8  # blobs, not single pixels
    dropped_at_edges = (~valid[edges & (clean > 0)]).mean()
    assert dropped_at_edges == pytest.approx(spec.noise.edge_dropout_prob, abs=0.08)
    ok = steady & valid
    z = clean[ok]
    sigma_z = spec.noise.quadratic_sigma_per_m * z**2
    expected = np.sqrt(np.mean(sigma_z**2) + spec.noise.quantum_m**2 / 12)  # + rounding
    assert (noisy[ok] - z).std() == pytest.approx(expected, rel=0.1)
    far, near = z > np.quantile(z, 0.8), z < np.quantile(z, 0.2)
    assert (noisy[ok][far] - z[far]).std() > 1.3 * (noisy[ok][near] - z[near]).std()


def test_noise_is_seeded_per_capture(world1):
    spec, T = _system(2)
    spec = _scaled(spec, 4)
    first = [_camera(spec, T, SimContext(world=world1, seed=5)).capture().depth_m for _ in range(2)]
    np.testing.assert_array_equal(first[0], first[1])
    cam = _camera(spec, T, SimContext(world=world1, seed=5))
    a, b = cam.capture().depth_m, cam.capture().depth_m
    assert not np.array_equal(a, b)
    other_seed = _camera(spec, T, SimContext(world=world1, seed=6)).capture().depth_m
    assert not np.array_equal(a, other_seed)


def test_removed_object_vanishes_and_held_object_is_rendered():
    world = make_world(3, 1)
    spec, T = _system(1)
    spec = _noise_free(_scaled(spec, 4))
    sim = SimContext(world=world)
    cam = _camera(spec, T, sim)
    before, labels = cam.capture_with_labels()
    target = world.objects[0]
    where = labels == target.obj_id
    assert where.sum() > 50
    target.on_table = False
    world.touch()
    after, labels_after = cam.capture_with_labels()
    assert not np.any(labels_after == target.obj_id)
    assert np.all(after.depth_m[where] > before.depth_m[where])  # now the table behind it
    sim.held_obj_id = target.obj_id  # lifted by the gripper: visible again
    _, labels_held = cam.capture_with_labels()
    assert np.any(labels_held == target.obj_id)


def test_colour_is_the_object_colour_shaded(world1):
    spec, T = _system(1)
    frame, labels = _camera(_scaled(spec, 4), T, SimContext(world=world1)).capture_with_labels()
    assert frame.color.dtype == np.uint8 and frame.color.shape == frame.depth_m.shape + (3,)
    for obj in world1.objects:
        rgb = frame.color[labels == obj.obj_id].astype(float)
        base = np.array(obj.color_rgb, dtype=float)
        gain = rgb.sum(axis=1) / base.sum()
        assert np.all((gain > 0.3) & (gain <= 1.0))
        np.testing.assert_allclose(rgb, gain[:, None] * base, atol=1.5)  # hue kept, only shaded
    first_pixels = {tuple(frame.color[labels == o.obj_id][0]) for o in world1.objects}
    assert len(first_pixels) == len(world1.objects)


def test_frame_metadata_and_depth_range(world1):
    spec, T = _system(1)
    spec = _noise_free(_scaled(spec, 8))
    sim = SimContext(world=world1)
    sim.advance(1.25)
    frame = _camera(spec, T, sim).capture()
    assert frame.stamp_s == 1.25 and frame.serial == "sim-ainstec_pro_l_200"
    np.testing.assert_array_equal(frame.T_base_cam, T)
    assert frame.intrinsics == spec.intrinsics
    assert _camera(spec, T, sim, serial="ABC123").serial == "ABC123"
    assert _camera(dataclasses.replace(spec, serial="X9"), T, sim, serial="ABC123").serial == "X9"
    # pixels beyond depth_max_m (most of the table, ~0.80 m away) carry no return
    near = _camera(dataclasses.replace(spec, depth_max_m=0.79), T, sim).capture().depth_m
    np.testing.assert_array_equal(near, np.where(frame.depth_m <= 0.79, frame.depth_m, 0.0))
    assert 0.0 < (near > 0).mean() < 0.5
