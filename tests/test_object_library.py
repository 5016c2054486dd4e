"""The wide object library (simulators/library.py) and realism `library`: a fixed held-out
split, closed graspable solids, scenes that keep the scene rules, worlds unchanged with it
off, and library objects in the MuJoCo and camera twins."""

from __future__ import annotations

import dataclasses
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from cell.config import load_system
from cell.wiring import T_base_cam_of, camera_spec_of, gripper_spec_of
from hal.base import CameraIntrinsics
from hal.specs import DepthNoise
from simulators import dataset, library
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from simulators.geometry import (footprint_clearance, is_closed_and_oriented, objects_touching,
                                 signed_volume)
from simulators.library import (HEIGHT_RANGE_M, LARGE_HEIGHT_RANGE_M, LARGE_MAX_LENGTH_M,
                                LARGE_SUFFIX, LARGE_WIDTH_RANGE_M, LIBRARY_PREFIX, MAX_LENGTH_M,
                                WIDTH_RANGE_M, UnusableObject, library_shape, split_kinds,
                                split_of)
from simulators.realism import Realism
from simulators.scenarios import (PICK_MAX_XY_M, PICK_MIN_XY_M, STACK_SUPPORT_KINDS, UNSEEN_GAP_M,
                                  make_boxes_world, make_world, physical_problems,
                                  stacked_or_touching_fraction)
from simulators.shapes import make_shape
from simulators.world import SimObject, World
from tests.conftest import CONFIGS

LIBRARY = Realism(library=True)
SEEDS = (0, 1, 2)


def _library_objects(world: World) -> list[SimObject]:
    return [o for o in world.objects if o.kind.startswith(LIBRARY_PREFIX)]


def _height_above_table(world: World, obj: SimObject) -> np.ndarray:
    return (obj.vertices_base() - world.table_point) @ world.table_normal


# ---------------------------------------------------------------- the split
def test_split_is_disjoint_fixed_and_holds_out_a_fifth():
    train, held_out = split_kinds("train"), split_kinds("eval")
    assert not set(train) & set(held_out)
    assert sorted(train + held_out) == [f"lib_{i:03d}" for i in range(1000)]
    assert (len(train), len(held_out)) == (792, 208)  # EVAL_SHARE 0.2 by the names' sha256
    assert held_out[:4] == ("lib_000", "lib_007", "lib_008", "lib_018")  # never changes
    assert all(split_of(k) == "eval" for k in held_out)
    with pytest.raises(ValueError, match="unknown library split 'test'"):
        split_kinds("test")
    with pytest.raises(ValueError, match="unknown library split"):
        make_world(3, 0, LIBRARY, split="test")


# ---------------------------------------------------------------- the solids
@pytest.mark.parametrize("kind", ["lib_000", "lib_001", "lib_007", "lib_010", "lib_123", "lib_500",
                                  "lib_746", "lib_999"])
def test_library_shapes_are_closed_graspable_solids(kind):
    s = make_shape(kind)
    v = s.mesh.vertices
    assert s.kind == kind and not s.seen and s.support_half_extents_m is None
    assert s.mesh.triangles.dtype == np.int32 and v.dtype == np.float64
    assert is_closed_and_oriented(s.mesh) and signed_volume(s.mesh) > 0.0
    assert v[:, 2].min() == 0.0
    assert HEIGHT_RANGE_M[0] - 1e-9 <= v[:, 2].max() <= HEIGHT_RANGE_M[1] + 1e-9
    assert np.ptp(v[:, :2], axis=0).max() <= MAX_LENGTH_M + 1e-9
    # Narrowest width (across the jaws) within range: some yaw fits the 85 mm opening.
    widths = [np.ptp(v[:, :2] @ [np.cos(a), np.sin(a)]) for a in np.linspace(0, np.pi, 361)]
    assert WIDTH_RANGE_M[0] - 1e-3 <= min(widths) <= WIDTH_RANGE_M[1] + 1e-9
    # It rests on a face of its hull with the centre of mass over it: the origin (under the
    # centre of mass) lies inside the convex hull of the vertices on the table.
    foot = ConvexHull(v[v[:, 2] < 1e-7, :2])
    assert np.all(foot.equations[:, 2] < 0.0)  # the origin is inside every edge


def _narrowest(v: np.ndarray) -> float:
    return min(np.ptp(v[:, :2] @ [np.cos(a), np.sin(a)]) for a in np.linspace(0, np.pi, 361))


@pytest.mark.parametrize("kind", ["lib_001", "lib_123", "lib_500"])
def test_a_large_kind_is_its_source_object_grown_into_the_large_ranges(kind):
    small, large = make_shape(kind), make_shape(kind + LARGE_SUFFIX)
    v, v0 = large.mesh.vertices, small.mesh.vertices
    assert large.kind == kind + LARGE_SUFFIX and split_of(large.kind) == split_of(kind)
    assert is_closed_and_oriented(large.mesh) and signed_volume(large.mesh) > 0.0
    np.testing.assert_array_equal(large.mesh.triangles, small.mesh.triangles)
    ratio = v[:, 2].max() / v0[:, 2].max()  # one scale: the same solid, larger
    np.testing.assert_allclose(v, v0 * ratio, atol=1e-9)
    assert ratio > 1.0 and v[:, 2].max() <= LARGE_HEIGHT_RANGE_M[1] + 1e-9
    assert np.ptp(v[:, :2], axis=0).max() <= LARGE_MAX_LENGTH_M + 1e-9
    assert LARGE_WIDTH_RANGE_M[0] - 1e-3 <= _narrowest(v) <= LARGE_WIDTH_RANGE_M[1] + 1e-9


def test_large_kinds_stand_in_in_training_scenes_only():
    def kinds(split):
        return [o.kind for s in (2, 3, 5) for seed in range(6)
                for o in _library_objects(make_world(s, seed, LIBRARY, split=split))]
    train, held_out = kinds("train"), kinds("eval")
    assert not any(k.endswith(LARGE_SUFFIX) for k in held_out)
    large = [k for k in train if k.endswith(LARGE_SUFFIX)]
    assert 0.1 <= len(large) / len(train) <= 0.5, (len(large), len(train))


def test_a_source_object_without_a_valid_solid_is_refused_with_its_reason():
    with pytest.raises(UnusableObject, match="lib_168: its mesh has empty or non-finite pieces"):
        library_shape("lib_168")  # a NaN vertex in pybullet's file
    with pytest.raises(KeyError, match="unknown library kind 'lib_1000'"):
        make_shape("lib_1000")


def test_missing_pybullet_data_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet_data", None)
    with pytest.raises(ImportError, match="pip install pybullet"):
        library._source_dir()


# ---------------------------------------------------------------- in scenes
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("scenario", [2, 3, 4, 5])
def test_library_objects_keep_the_scene_rules(scenario, seed):
    world = make_world(scenario, seed, LIBRARY)
    assert physical_problems(world) == []
    assert 4 <= len(world.objects) <= 8 and not any(o.seen for o in world.objects)
    assert all(split_of(o.kind) == "eval" for o in _library_objects(world))
    for o in world.objects:
        xy = o.vertices_base()[:, :2]
        assert np.all(xy >= PICK_MIN_XY_M) and np.all(xy <= PICK_MAX_XY_M), o.kind
    grounded = {o.obj_id for o in world.objects if _height_above_table(world, o).min() < 1e-9}
    for i, a in enumerate(world.objects):
        for b in world.objects[i + 1:]:
            gap = footprint_clearance(a, b)
            if a.obj_id in grounded and b.obj_id in grounded:
                assert gap >= UNSEEN_GAP_M - 1e-9, (a.kind, b.kind)
            else:  # a stacked object touches its support, keeps half the gap to the others
                assert objects_touching(a, b, 1e-4) or gap >= UNSEEN_GAP_M / 2 - 1e-9
    if scenario in (2, 5):
        assert stacked_or_touching_fraction(world) >= 0.3
    if scenario == 4:
        assert [o.kind for o in world.objects].count("long_can") == 1


def test_library_objects_stand_in_for_unseen_ones_and_on_supports():
    worlds = [make_world(s, seed, LIBRARY) for s in (2, 3, 4, 5) for seed in SEEDS]
    share = np.mean([len(_library_objects(w)) / len(w.objects) for w in worlds])
    assert 0.35 <= share <= 0.8, share  # supports and the long can stay
    assert len({o.kind for w in worlds for o in _library_objects(w)}) >= 25
    stacked = [(w, o) for w in worlds if w.scenario in (2, 5) for o in _library_objects(w)
               if _height_above_table(w, o).min() > 0.01]
    assert stacked, "no library object stands on a support"
    for w, o in stacked:
        support = [s for s in w.objects if s is not o and objects_touching(o, s, 1e-4)]
        assert any(s.kind in STACK_SUPPORT_KINDS[w.scenario] for s in support)


def test_training_data_draws_the_train_split(monkeypatch, tmp_path):
    assert all(split_of(o.kind) == "train" for seed in SEEDS
               for o in _library_objects(make_world(5, seed, LIBRARY, split="train")))
    assert all(split_of(o.kind) == "eval" for seed in SEEDS  # cell eval segmentation / table
               for o in _library_objects(dataset.world_of(5, seed, LIBRARY)))
    splits = []
    real = dataset.make_world
    monkeypatch.setattr(dataset, "make_world", lambda *a: splits.append(a[3]) or real(*a))
    for name in ("render_scene", "save_scene", "save_meta"):  # only the worlds matter here
        monkeypatch.setattr(dataset, name, lambda *a, **k: {})
    rig = dataset.CaptureRig(SimpleNamespace(model="d455"), np.eye(4), np.zeros(3), np.ones(3), 0.005)
    dataset.generate_dataset(rig, "system2.yaml", 3, 2, 0, tmp_path / "set", realism=LIBRARY)
    assert splits == ["train", "train"]


# ---------------------------------------------------------------- off: unchanged
@pytest.mark.parametrize("scenario", [1, 2, 3, 4, 5, 6])
def test_with_library_off_worlds_are_unchanged(scenario):
    """Off (whatever the split) draws what it drew before; on, scenarios 1 and 6 and the
    boxes worlds (seen blocks only) keep their objects too."""
    base = make_world(scenario, 3)
    others = [make_world(scenario, 3, Realism.OFF, split="train"),
              make_world(scenario, 3, Realism(print=True))]
    if scenario in (1, 6):
        others.append(make_world(scenario, 3, LIBRARY))
    for other in others:
        assert [o.kind for o in other.objects] == [o.kind for o in base.objects]
        for a, b in zip(base.objects, other.objects):
            np.testing.assert_array_equal(a.T_base_obj, b.T_base_obj)
            np.testing.assert_array_equal(a.vertices_obj, b.vertices_obj)
    boxes, boxes_lib = make_boxes_world(3), make_boxes_world(3, LIBRARY)
    for a, b in zip(boxes.objects, boxes_lib.objects, strict=True):
        np.testing.assert_array_equal(a.T_base_obj, b.T_base_obj)


# ---------------------------------------------------------------- in the twins
def test_a_library_object_is_a_mujoco_body_resting_on_its_face():
    from simulators.physics import LIBRARY_MATERIAL, MujocoPhysics, material_of

    world = make_world(1, 0)
    shape = make_shape("lib_000")  # CoACD takes ~2 s for it (then it is in the user cache)
    R = Rotation.align_vectors([world.table_normal], [[0.0, 0.0, 1.0]])[0].as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.47, 0.0, world.table_height_at(0.47, 0.0))
    world.objects = [SimObject(0, shape.kind, False, shape.mesh.vertices, shape.mesh.triangles, T)]
    world.touch()
    assert material_of("lib_000") is LIBRARY_MATERIAL
    physics = MujocoPhysics(world, gripper_spec_of(load_system(CONFIGS / "system2.yaml")))
    model = physics.model
    body = model.body("obj0")
    assert body.mass[0] > 0.001
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body.id]
    assert len(geoms) >= 1 and all(model.geom_contype[g] != 0 for g in geoms)
    settled = world.objects[0].T_base_obj  # settled: it stays where it stood, upright
    assert np.linalg.norm(settled[:3, 3] - T[:3, 3]) < 0.003
    assert settled[:3, 2] @ world.table_normal > np.cos(np.radians(3))


def test_the_camera_twin_labels_library_objects():
    cfg = load_system(CONFIGS / "system2.yaml")
    spec = dataclasses.replace(camera_spec_of(cfg), noise=DepthNoise(),  # no dropout
                               intrinsics=CameraIntrinsics(320, 180, 160.0, 160.0, 159.5, 89.5))
    world = make_world(3, 0, LIBRARY)
    assert len(_library_objects(world)) >= 2
    with SimCamera(spec, T_base_cam_of(cfg), {}, SimContext(world, seed=0)) as camera:
        frame, labels = camera.capture_with_labels()
    for obj in _library_objects(world):
        px = labels == obj.obj_id
        assert px.sum() > 30, obj.kind
        assert np.all(frame.depth_m[px] > 0)
