"""Procedural shapes, contact geometry and the seeded scenario worlds."""

from __future__ import annotations

import copy
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import yaml

from simulators import scenarios, shapes
from simulators.geometry import (TriMesh, footprint_clearance, interpenetration_depth,
                                 is_closed_and_oriented, objects_touching, signed_volume,
                                 surface_distance)
from simulators.scenarios import SCENARIOS, make_world, physical_problems, stacked_or_touching_fraction
from simulators.world import SimObject, World

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SEEDS = (0, 1, 2)


@lru_cache(maxsize=None)
def world(scenario: int, seed: int) -> World:
    """Shared, read-only worlds (tests that modify one work on a deep copy)."""
    return make_world(scenario, seed)


def _system(name: str) -> dict:
    return yaml.safe_load((CONFIGS / name).read_text())


def _translated(mesh: TriMesh, xyz) -> TriMesh:
    T = np.eye(4)
    T[:3, 3] = xyz
    return mesh.transformed(T)


# ---------------------------------------------------------------- shapes
@pytest.mark.parametrize("kind", sorted(shapes.SHAPE_BUILDERS))
def test_every_shape_is_closed_outward_and_stands_on_its_origin(kind):
    s = shapes.make_shape(kind)
    v = s.mesh.vertices
    assert s.kind == kind
    assert s.mesh.triangles.dtype == np.int32 and v.dtype == np.float64
    assert is_closed_and_oriented(s.mesh)
    assert signed_volume(s.mesh) > 0.0  # outward normals
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose((v[:, :2].min(0) + v[:, :2].max(0)) / 2, 0.0, atol=1e-9)


@pytest.mark.parametrize("kind, volume_m3", [
    ("block_75x25x25", 0.075 * 0.025 * 0.025),
    ("cylinder", math.pi * 0.02**2 * 0.04),
    ("ball", 4 / 3 * math.pi * 0.025**3),
    ("ring", 2 * math.pi**2 * 0.03 * 0.012**2),
    ("arch", 0.075 * 0.025 * 0.04 - math.pi * 0.0175**2 / 2 * 0.025),
    ("long_can", math.pi * 0.025**2 * 0.20),
    ("mug", math.pi * (0.035**2 * 0.09 - 0.031**2 * 0.084)),
])
def test_shape_volumes_match_their_solids(kind, volume_m3):
    # faceting removes at most ~3 % of a curved solid's volume
    assert signed_volume(shapes.make_shape(kind).mesh) == pytest.approx(volume_m3, rel=0.03)


def test_seen_blocks_fit_the_gripper_and_are_tall_enough():
    assert len(shapes.SEEN_BLOCK_SIZES_M) >= 4
    for kind in shapes.SEEN_BLOCK_SIZES_M:
        s = shapes.make_shape(kind)
        extent = np.ptp(s.mesh.vertices, axis=0)
        assert s.seen and min(extent[:2]) <= 0.06 and extent[2] >= 0.02, kind


def test_long_can_is_a_slippery_lying_cylinder():
    s = shapes.make_shape("long_can")
    extent = np.ptp(s.mesh.vertices, axis=0)
    assert s.slippery
    np.testing.assert_allclose(extent, [0.20, 0.05, 0.05], atol=1e-3)


def test_unknown_kind_is_refused():
    with pytest.raises(KeyError, match="unknown object kind"):
        shapes.make_shape("teapot")


# ---------------------------------------------------------------- contact geometry
def test_interpenetration_depth_of_overlapping_cubes():
    cube = shapes.box_mesh(0.025, 0.025, 0.025)
    overlapping = _translated(cube, (0.02, 0.005, 0.005))  # corners 5 mm deep in each other
    assert interpenetration_depth(cube, overlapping) == pytest.approx(0.005, abs=2e-4)
    assert surface_distance(cube, overlapping) == 0.0
    stacked = _translated(cube, (0.005, 0.0, 0.025))  # face on face
    assert interpenetration_depth(cube, stacked) < 1e-6
    assert objects_touching(cube, stacked, tol_m=1e-5)


def test_contained_mesh_counts_as_interpenetrating():
    big = shapes.box_mesh(0.05, 0.05, 0.05)
    small = _translated(shapes.box_mesh(0.01, 0.01, 0.01), (0, 0, 0.02))
    assert interpenetration_depth(big, small) == pytest.approx(0.02, abs=2e-4)


def test_touching_and_clearance_of_side_by_side_blocks():
    block = shapes.box_mesh(0.05, 0.025, 0.025)
    beside = _translated(block, (0.0505, 0.0, 0.0))
    assert surface_distance(block, beside) == pytest.approx(0.0005, abs=2e-5)
    assert objects_touching(block, beside, tol_m=0.001)
    assert not objects_touching(block, beside, tol_m=0.0002)
    far = _translated(block, (0.1, 0.0, 0.0))
    assert footprint_clearance(block, far) == pytest.approx(0.05, abs=1e-9)
    above = _translated(block, (0.0, 0.0, 0.1))  # same footprint, far in z
    assert footprint_clearance(block, above) == 0.0


# ---------------------------------------------------------------- worlds
def _poses(w: World) -> np.ndarray:
    return np.array([o.T_base_obj for o in w.objects])


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_same_seed_same_world_other_seed_other_world(scenario):
    a, b = make_world(scenario, 7), make_world(scenario, 7)
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]
    np.testing.assert_array_equal(_poses(a), _poses(b))
    assert [o.color_rgb for o in a.objects] == [o.color_rgb for o in b.objects]
    np.testing.assert_array_equal(a.table_normal, b.table_normal)
    c = make_world(scenario, 8)
    assert not np.array_equal(a.table_normal, c.table_normal)
    assert len(a.objects) != len(c.objects) or not np.allclose(_poses(a), _poses(c))


def test_unknown_scenario_is_refused():
    with pytest.raises(ValueError, match="unknown scenario"):
        make_world(9, 0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_world_is_physically_plausible(scenario, seed):
    assert physical_problems(world(scenario, seed)) == []


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_objects_stay_in_the_pick_area_with_distinct_colours(scenario, seed):
    w = world(scenario, seed)
    assert 4 <= len(w.objects) <= 8
    assert len({o.obj_id for o in w.objects}) == len(w.objects)
    assert len({o.color_rgb for o in w.objects}) == len(w.objects)
    for o in w.objects:
        xy = o.vertices_base()[:, :2]
        assert np.all(xy >= scenarios.PICK_MIN_XY_M) and np.all(xy <= scenarios.PICK_MAX_XY_M), o.kind
        assert o.on_table


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_object_classes_per_scenario(scenario, seed):
    kinds = [o.kind for o in world(scenario, seed).objects]
    seen = [o.seen for o in world(scenario, seed).objects]
    if scenario in (1, 6):
        assert all(seen) and set(kinds) <= set(shapes.SEEN_BLOCK_SIZES_M)
    else:
        assert not any(seen)
    if scenario == 2:
        assert set(kinds) <= set(scenarios.UNSEEN_BLOCK_KINDS)
    if scenario in (3, 5):
        assert set(kinds) <= set(scenarios.EVERYDAY_KINDS)
    if scenario == 4:
        can = [o for o in world(scenario, seed).objects if o.kind == "long_can"]
        assert len(can) == 1 and can[0].slippery
        assert len(set(kinds)) >= 5


def _heights_above_table(w: World, o: SimObject) -> np.ndarray:
    return (o.vertices_base() - w.table_point) @ w.table_normal


@pytest.mark.parametrize("seed", SEEDS)
def test_scenario_1_blocks_are_apart_and_on_the_table(seed):
    w = world(1, seed)
    assert 5 <= len(w.objects) <= 7
    for o in w.objects:
        assert _heights_above_table(w, o).min() == pytest.approx(0.0, abs=1e-9)
    for i, a in enumerate(w.objects):
        for b in w.objects[i + 1:]:
            assert footprint_clearance(a, b) >= 0.045


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("scenario", [2, 5])
def test_stacked_scenarios_have_objects_resting_on_others(scenario, seed):
    w = world(scenario, seed)
    assert stacked_or_touching_fraction(w) >= 0.3
    lifted = [o for o in w.objects if _heights_above_table(w, o).min() > 0.01]
    assert lifted, "nothing is stacked"


@pytest.mark.parametrize("seed", SEEDS)
def test_scenario_6_at_least_half_touch_a_neighbour_side_by_side(seed):
    w = world(6, seed)
    objs = w.objects
    touching = {o.obj_id for o in objs for p in objs if p is not o and objects_touching(o, p, 0.001)}
    assert len(touching) >= len(objs) / 2
    assert stacked_or_touching_fraction(w) == pytest.approx(len(touching) / len(objs))
    for o in objs:  # side by side, none stacked
        assert _heights_above_table(w, o).min() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("scenario", [1, 3, 4])
def test_spread_scenarios_have_nothing_touching(scenario):
    assert stacked_or_touching_fraction(world(scenario, 0)) == 0.0


@pytest.mark.parametrize("seed", SEEDS)
def test_table_is_tilted_and_static_structure_is_placed(seed):
    w = world(1, seed)
    tilt = math.degrees(math.acos(w.table_normal[2]))
    assert 0.2 <= tilt <= 0.8
    assert w.table_height_at(0.475, 0.0) == pytest.approx(0.0, abs=0.005)
    sysc = _system("system1.yaml")
    ws_min, ws_max = (np.array(sysc["workspace"][k]) for k in ("min", "max"))
    bin_min, bin_max = (np.array(sysc["place"][k]) for k in ("bin_min", "bin_max"))
    static = {s.kind: s for s in w.static}
    assert set(static) == {"table", "fixture_post", "place_bin"}
    assert all(s.obj_id < 0 for s in w.static)
    post = static["fixture_post"].vertices_base()
    overlap = np.minimum(post.max(0), ws_max) - np.maximum(post.min(0), ws_min)
    assert overlap.min() < 0.0, "the fixture must lie outside the workspace box"
    assert np.ptp(post[:, 2]) >= 0.2
    bin_v = static["place_bin"].vertices_base()
    # the config's bin box is the bin's inside: its walls stand just around it, as high as
    # BIN_HEIGHT_M (the tilted table, up to 0.8°, moves them by up to 8 mm)
    wall = scenarios.BIN_WALL_M
    np.testing.assert_allclose(bin_v[:, :2].min(0), bin_min[:2] - wall, atol=0.003)
    np.testing.assert_allclose(bin_v[:, :2].max(0), bin_max[:2] + wall, atol=0.003)
    assert bin_v[:, 2].min() >= bin_min[2] and bin_v[:, 2].max() <= bin_max[2]
    assert bin_v[:, 2].max() == pytest.approx(scenarios.BIN_HEIGHT_M, abs=0.008)
    assert bin_v[:, 1].max() < scenarios.PICK_MIN_XY_M[1]
    slab = static["table"].vertices_base()
    assert slab[:, 0].min() < 0.1 and slab[:, 0].max() > 0.8 and slab[:, 1].min() < -0.6
    top = slab[_heights_above_table(w, static["table"]) > -1e-9]
    assert len(top) == 4  # the slab's top face is the tilted table plane


def _copy_with(w: World, index: int, dz_m: float = 0.0, onto: int | None = None) -> World:
    w = copy.deepcopy(w)
    o = w.objects[index]
    if onto is not None:
        o.T_base_obj = w.objects[onto].T_base_obj.copy()
    o.T_base_obj[:3, 3] += dz_m * w.table_normal
    return w


def test_plausibility_checker_catches_sinking_floating_and_overlap():
    w = world(1, 0)
    assert any("sinks" in p for p in physical_problems(_copy_with(w, 0, dz_m=-0.003)))
    assert any("floats" in p for p in physical_problems(_copy_with(w, 0, dz_m=0.003)))
    assert any("interpenetrate" in p for p in physical_problems(_copy_with(w, 1, onto=0)))
    w2 = world(2, 0)
    top = max(w2.objects, key=lambda o: _heights_above_table(w2, o).min())
    sunk = _copy_with(w2, w2.objects.index(top), dz_m=-0.002)
    assert any("interpenetrate" in p for p in physical_problems(sunk))
