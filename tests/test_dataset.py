"""Boxes training worlds, the dataset generator and the cdrgp-boxes-v1 reader/validator."""

from __future__ import annotations

import json
import shutil
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from perception.dataset import (BACKGROUND_CLASS, BACKGROUND_INSTANCE, CLASSES, FORMAT, UNSEEN_LABEL,
                                DatasetError, check_disjoint_seeds, iter_scenes, load_meta,
                                load_scene, save_meta, scene_path, validate_scene)
from perception.deproject import camera_to_base, depth_to_points_cam
from simulators import shapes
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from cell.wiring import capture_rig_of_system as rig_of_system
from simulators.dataset import generate_dataset
from simulators.geometry import objects_touching
from simulators.scenarios import (BOXES_N_BLOCKS, BOXES_SCENARIO, TOUCH_TOL_M, make_boxes_world,
                                  make_world, physical_problems)

REPO = Path(__file__).resolve().parents[1]
SYSTEM1, SYSTEM2 = REPO / "configs" / "system1.yaml", REPO / "configs" / "system2.yaml"
WORLD_SEEDS = range(24)


@lru_cache(maxsize=None)
def boxes_world(seed: int):
    return make_boxes_world(seed)


def world_of_scene(scene: dict):
    scenario, seed = int(scene["scenario"]), int(scene["seed"])
    return boxes_world(seed) if scenario == BOXES_SCENARIO else make_world(scenario, seed)


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict[str, Path]:
    """Small sets shared by the tests (generation is the slow part): AiNSTEC boxes twice
    with the same seed, D455 on scenario 6 and 2, and D455 scenario 6 with jitter."""
    root = tmp_path_factory.mktemp("sets")
    return {
        "s1": generate_dataset(rig_of_system(SYSTEM1), str(SYSTEM1), "boxes", 2, 0, root / "s1"),
        "s1_again": generate_dataset(rig_of_system(SYSTEM1), str(SYSTEM1), "boxes", 2, 0, root / "s1_again"),
        "s2": generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), 6, 2, 10, root / "s2"),
        "s2_unseen": generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), 2, 1, 20, root / "s2_unseen"),
        "s2_jitter": generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), 6, 1, 10, root / "s2_jitter", camera_pose_jitter=True),
    }


# ---------------------------------------------------------------- boxes worlds
def side_contacts(world) -> set[int]:
    """Ids of blocks standing on the table that touch another such block side by side."""
    on_table = [o for o in world.objects
                if ((o.vertices_base() - world.table_point) @ world.table_normal).min() < 1e-6]
    return {o.obj_id for a in on_table for b in on_table if a is not b and objects_touching(a, b, TOUCH_TOL_M)
            for o in (a, b)}


def stacked(world) -> set[int]:
    return {o.obj_id for o in world.objects
            if ((o.vertices_base() - world.table_point) @ world.table_normal).min() > 1e-3}


def test_boxes_world_is_seeded_and_holds_seen_blocks_only():
    a, b, other = make_boxes_world(3), make_boxes_world(3), make_boxes_world(4)
    assert a.scenario == BOXES_SCENARIO and a.seed == 3
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        np.testing.assert_array_equal(oa.T_base_obj, ob.T_base_obj)
    assert not np.array_equal(a.table_normal, other.table_normal)
    for seed in WORLD_SEEDS:
        w = boxes_world(seed)
        assert BOXES_N_BLOCKS[0] <= len(w.objects) <= BOXES_N_BLOCKS[1]
        assert all(o.seen and o.kind in shapes.SEEN_BLOCK_SIZES_M for o in w.objects)


@pytest.mark.parametrize("seed", WORLD_SEEDS)
def test_boxes_world_is_physically_valid(seed):
    assert physical_problems(boxes_world(seed)) == []


def test_boxes_worlds_mix_apart_touching_and_stacked_layouts():
    worlds = [boxes_world(s) for s in WORLD_SEEDS]
    touching = [len(side_contacts(w)) / len(w.objects) for w in worlds]
    n_stacked = [len(stacked(w)) for w in worlds]
    assert sum(t > 0 for t in touching) >= len(worlds) // 3  # side-by-side contact is common
    assert sum(t > 0.5 for t in touching) >= 3  # some scenes where most blocks touch
    assert sum(n > 0 for n in n_stacked) >= len(worlds) // 4
    assert any(t == 0 and n == 0 for t, n in zip(touching, n_stacked))  # and loose-only scenes


# ---------------------------------------------------------------- generator
def test_classes_follow_the_seen_block_order():
    assert CLASSES == ("background", *shapes.SEEN_BLOCK_SIZES_M)


def test_meta_records_camera_kind_and_seeds(sets):
    m1, m2 = load_meta(sets["s1"]), load_meta(sets["s2"])
    assert m1 == {"format": FORMAT, "camera": "ainstec_pro_l_200", "system": str(SYSTEM1),
                  "voxel_size_m": 0.005, "classes": list(CLASSES), "kind": "boxes", "seeds": [0, 1],
                  "n_scenes": 2, "camera_pose_jitter": False}
    assert (m2["camera"], m2["kind"], m2["seeds"]) == ("realsense_d455", "scenario6", [10, 11])
    assert load_meta(sets["s2_jitter"])["camera_pose_jitter"] is True


def test_same_seed_gives_identical_scenes(sets):
    for a, b in zip(iter_scenes(sets["s1"]), iter_scenes(sets["s1_again"]), strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    s0, s1 = list(iter_scenes(sets["s1"]))
    assert len(s0["xyz"]) != len(s1["xyz"])


@pytest.mark.parametrize("name", ["s1", "s2", "s2_unseen", "s2_jitter"])
def test_labels_are_consistent(sets, name):
    meta = load_meta(sets[name])
    for scene in iter_scenes(sets[name]):
        world = world_of_scene(scene)
        sem, inst = scene["semantic"], scene["instance"]
        np.testing.assert_array_equal(inst == BACKGROUND_INSTANCE, sem == BACKGROUND_CLASS)
        assert 0.2 < np.mean(inst == BACKGROUND_INSTANCE) < 0.98  # table and objects both seen
        for obj_id in np.unique(inst[inst >= 0]):
            obj = world.get(int(obj_id))
            expected = CLASSES.index(obj.kind) if obj.seen else UNSEEN_LABEL
            assert set(np.unique(sem[inst == obj_id])) == {expected}
        # xyz lie in the pick area, on or above the true table plane (within noise)
        rig = rig_of_system(meta["system"])
        assert np.all(scene["xyz"] >= rig.pick_min_m - 1e-6) and np.all(scene["xyz"] <= rig.pick_max_m + 1e-6)
        height = scene["xyz"] @ scene["table_normal"] - scene["table_offset"]
        assert np.percentile(height[inst == BACKGROUND_INSTANCE], [5, 95]) == pytest.approx([0, 0], abs=0.004)


def test_unseen_objects_get_the_unseen_label(sets):
    (scene,) = iter_scenes(sets["s2_unseen"])
    assert set(np.unique(scene["semantic"])) == {BACKGROUND_CLASS, UNSEEN_LABEL}


def visible_pixels(system: Path, world, seed: int) -> dict[int, int]:
    """Pixels with a return inside the pick area per object id, from the camera twin."""
    rig = rig_of_system(system)
    with SimCamera(rig.camera, rig.T_base_cam, {}, SimContext(world, seed=seed)) as camera:
        frame, labels = camera.capture_with_labels()
    p_cam, pixel = depth_to_points_cam(frame.depth_m, frame.intrinsics.K)
    p = camera_to_base(p_cam, rig.T_base_cam[:3, :3], rig.T_base_cam[:3, 3])
    inside = np.all((p >= rig.pick_min_m) & (p <= rig.pick_max_m), axis=1)
    ids, counts = np.unique(labels.reshape(-1)[pixel[inside]], return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts) if i >= 0}


def test_instances_are_the_visible_objects(sets):
    # An object seen by >= 300 pixels (about 4 voxels of AiNSTEC points) must be an
    # instance; every instance is an object of the world that some pixel sees.
    for scene in iter_scenes(sets["s1"]):
        seed = int(scene["seed"])
        seen = visible_pixels(SYSTEM1, boxes_world(seed), seed)
        instances = set(np.unique(scene["instance"][scene["instance"] >= 0]).tolist())
        assert {i for i, n in seen.items() if n >= 300} <= instances <= set(seen)
        assert len(instances) >= 3


def test_both_cameras_give_clouds_of_their_density(sets):
    n1 = [len(s["xyz"]) for s in iter_scenes(sets["s1"])]
    n2 = [len(s["xyz"]) for s in iter_scenes(sets["s2"])]
    assert min(n1 + n2) > 8000  # the 0.40 × 0.52 m pick area alone holds ~8300 voxels
    rgb = next(iter_scenes(sets["s2"]))["rgb"]
    assert rgb.std() > 10  # shaded colours, not a constant fill


def test_pose_jitter_moves_the_view_but_keeps_geometry(sets):
    plain, jittered = next(iter_scenes(sets["s2"])), next(iter_scenes(sets["s2_jitter"]))
    assert int(plain["seed"]) == int(jittered["seed"])
    assert len(plain["xyz"]) != len(jittered["xyz"])
    # same world: the same objects, and the table where it truly is
    assert set(np.unique(plain["instance"])) == set(np.unique(jittered["instance"]))
    h = jittered["xyz"] @ jittered["table_normal"] - jittered["table_offset"]
    assert np.median(np.abs(h[jittered["instance"] < 0])) < 0.002


def test_bad_arguments_are_refused(tmp_path, sets):
    for kind in (7, 0, True, "box"):
        with pytest.raises(ValueError, match="dataset kind"):
            generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), kind, 1, 0, tmp_path / "x")
    with pytest.raises(ValueError, match="n_scenes"):
        generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), "boxes", 0, 0, tmp_path / "x")
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        generate_dataset(rig_of_system(SYSTEM2), str(SYSTEM2), "boxes", 1, 0, sets["s2"])
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------- seeds and format
def write_meta(directory: Path, kind: str, seeds: list[int]) -> Path:
    directory.mkdir(parents=True)
    save_meta(directory, {"format": FORMAT, "camera": "realsense_d455", "system": "configs/system2.yaml",
                          "voxel_size_m": 0.005, "classes": list(CLASSES), "kind": kind,
                          "seeds": seeds, "n_scenes": len(seeds)})
    return directory


def test_overlapping_seeds_are_detected(tmp_path, sets):
    check_disjoint_seeds(sets["s1"], sets["s2"], sets["s2_unseen"])  # disjoint: no error
    with pytest.raises(DatasetError, match=r"share 2 world\(s\): boxes seed 0, boxes seed 1"):
        check_disjoint_seeds(sets["s1"], sets["s1_again"])
    train = write_meta(tmp_path / "train", "boxes", list(range(0, 100)))
    val = write_meta(tmp_path / "val", "boxes", list(range(95, 120)))
    other_kind = write_meta(tmp_path / "test6", "scenario6", list(range(0, 10)))
    with pytest.raises(DatasetError, match=r"share 5 world\(s\): boxes seed 95, boxes seed 96, "
                                           r"boxes seed 97, boxes seed 98, boxes seed 99;"):
        check_disjoint_seeds(train, val)
    check_disjoint_seeds(train, other_kind)  # same seeds, different worlds


def test_incomplete_or_foreign_sets_are_refused(tmp_path, sets):
    with pytest.raises(DatasetError, match="meta.json: not found"):
        load_meta(tmp_path)
    meta = load_meta(sets["s2"])
    bad_metas = [({"format": "cdrgp-boxes-v0"}, "unknown format 'cdrgp-boxes-v0'"),
                 ({"n_scenes": 3}, "need n_scenes = 3 distinct seeds"),
                 ({"seeds": [1, 1]}, "distinct"),
                 ({"kind": "scenario"}, "kind must be"),
                 ({"voxel_size_m": True}, "voxel_size_m must be a number"),
                 ({"classes": ["background"]}, "classes"),
                 ({"extra": 1}, "unknown key"),
                 ({"camera": None}, "camera must be a string")]
    for i, (change, match) in enumerate(bad_metas):
        d = tmp_path / f"bad{i}"
        d.mkdir()
        (d / "meta.json").write_text(json.dumps({**meta, **change}))
        with pytest.raises(DatasetError, match=match):
            load_meta(d)
    d = tmp_path / "missing"
    d.mkdir()
    (d / "meta.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "seeds"}))
    with pytest.raises(DatasetError, match="missing key"):
        load_meta(d)


def test_scene_files_out_of_order_are_refused(tmp_path, sets):
    swapped = tmp_path / "swapped"
    shutil.copytree(sets["s2"], swapped)
    scene_path(swapped, 0).rename(tmp_path / "tmp.npz")
    scene_path(swapped, 1).rename(scene_path(swapped, 0))
    (tmp_path / "tmp.npz").rename(scene_path(swapped, 1))
    with pytest.raises(DatasetError, match="seed 11, scenario 6 but meta.json says seed 10"):
        list(iter_scenes(swapped))
    missing = tmp_path / "missing"
    shutil.copytree(sets["s2"], missing)
    scene_path(missing, 1).unlink()
    with pytest.raises(DatasetError, match="scene_00001.npz: scene file not found"):
        list(iter_scenes(missing))


def test_scene_validation_names_the_problem(sets):
    good = load_scene(scene_path(sets["s2"], 0))
    validate_scene(good)
    n = len(good["xyz"])
    some = np.flatnonzero(good["instance"] >= 0)[0]
    two_classes = good["semantic"].copy()
    two_classes[some] = 1 + (two_classes[some] % (len(CLASSES) - 1))
    bg_mismatch = good["instance"].copy()
    bg_mismatch[some] = BACKGROUND_INSTANCE
    for change, match in [({"xyz": good["xyz"].astype(np.float64)}, "xyz must be float32"),
                          ({"rgb": good["rgb"][:, :2]}, r"rgb must be uint8 of shape \(%d, 3\)" % n),
                          ({"semantic": good["semantic"][:-1]}, "semantic must be int16"),
                          ({"seed": 10}, "seed must be int64 of shape ().*not an array"),
                          ({"semantic": np.full(n, 7, np.int16)}, "neither"),
                          ({"semantic": two_classes}, "more than one semantic class"),
                          ({"instance": bg_mismatch}, "background points"),
                          ({"table_normal": 2 * good["table_normal"]}, "unit vector"),
                          ({"extra": np.zeros(1)}, "unknown array")]:
        with pytest.raises(DatasetError, match=match):
            validate_scene({**good, **change})
    with pytest.raises(DatasetError, match="missing array"):
        validate_scene({k: v for k, v in good.items() if k != "table_offset"})
