"""The realism knob (simulators/realism.py): off is the twins as they were, to the bit; each
effect does what it models (print, one-colour scenes, table texture, background structure,
the D455's and the AiNSTEC's artefacts); same seed, same frame."""

from __future__ import annotations

import colorsys
import dataclasses
import hashlib
from functools import lru_cache

import numpy as np
import pytest
from pydantic import ValidationError

from cell.cli import EXIT_CONFIG, main
from cell.config import CameraFile, load_system
from cell.wiring import T_base_cam_of, camera_spec_of
from hal.base import CameraIntrinsics
from hal.specs import CameraSpec, DepthNoise
from simulators import realism
from simulators.camera_twin import BACKGROUND_LABEL, SimCamera
from simulators.context import SimContext
from simulators.dataset import CaptureRig, render_scene, world_of
from simulators.geometry import convex_polygon_distance, footprint_xy
from simulators.realism import EFFECTS, Realism
from simulators.scenarios import (BACKGROUND_GAP_M, BACKGROUND_KINDS, make_boxes_world, make_world,
                                  physical_problems)
from simulators.world import World
from tests.conftest import CONFIGS

# The pick area of both system files (base frame): perception crops to it.
PICK_MIN_M, PICK_MAX_M = np.array([0.28, -0.26, -0.01]), np.array([0.68, 0.26, 0.30])
D455_SMALL = CameraIntrinsics(160, 90, 80.0, 80.0, 79.5, 44.5)  # as tests/test_recording.py
D455_MEDIUM = CameraIntrinsics(320, 180, 160.0, 160.0, 159.5, 89.5)
AINSTEC_SMALL = CameraIntrinsics(203, 155, 218.75, 218.75, 101.4375, 77.4375)  # 1624×1240 / 8
AINSTEC_MEDIUM = CameraIntrinsics(406, 310, 437.5, 437.5, 202.75, 154.75)  # / 4
# sha256 of depth, colour and labels of frames rendered before the knob existed
# ((system, scenario, seed, image) -> first 16 hex digits). Both tables re-pinned when the
# twin's bin grew to 280 mm (tree a87153c); with the old bin's two constants the old
# digests came back, so nothing else in these frames changed. The AiNSTEC frames differ in
# their last bits from one CPU kind to another: the second digest is the same tree
# (c77dc8b, whose CI passed with the first) rendered on an AMD EPYC without AVX-512.
FRAMES_BEFORE_THE_KNOB = {
    (2, 2, 3, D455_SMALL): ("fa69a5f7a5052ef9",),
    (2, 5, 1, D455_SMALL): ("fe97f0c519fd5a67",),
    (1, 2, 3, AINSTEC_SMALL): ("db337d7aa81075d9", "c673c52c0f03c5a3"),
    (1, 5, 1, AINSTEC_SMALL): ("06c8233d1991d62e", "e05f2d4d2a1d1298"),
}
# The same with every effect but `library` on, rendered before `library` existed.
ALL_BUT_LIBRARY = Realism(print=True, one_colour=True, table=True, background=True, sensor=True)
FRAMES_BEFORE_THE_LIBRARY = {
    (2, 3, 2, D455_SMALL): ("ffcd27cc1971afd1",),
    (1, 5, 0, AINSTEC_SMALL): ("3cb54eb4506832cd", "f8f79c85694d535b"),
}


@lru_cache(maxsize=None)
def _system(n: int) -> tuple[CameraSpec, np.ndarray]:
    cfg = load_system(CONFIGS / f"system{n}.yaml")
    return camera_spec_of(cfg), T_base_cam_of(cfg)


def _spec(n: int, intrinsics: CameraIntrinsics, noise_free: bool = False, **artefacts) -> CameraSpec:
    spec, _ = _system(n)
    spec = dataclasses.replace(spec, intrinsics=intrinsics,
                               artefacts=dataclasses.replace(spec.artefacts, **artefacts))
    return dataclasses.replace(spec, noise=DepthNoise()) if noise_free else spec


def _capture(world: World, spec: CameraSpec, n: int, seed: int = 0):
    with SimCamera(spec, _system(n)[1], {}, SimContext(world, seed=seed)) as cam:
        return cam.capture_with_labels()


def _digest(frame, labels) -> str:
    h = hashlib.sha256()
    for a in (frame.depth_m, frame.color, labels):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _back_project(depth_m: np.ndarray, spec: CameraSpec, T_base_cam: np.ndarray) -> np.ndarray:
    K = spec.intrinsics
    v, u = np.mgrid[0:K.height_px, 0:K.width_px]
    p_cam = np.stack([(u - K.cx) / K.fx * depth_m, (v - K.cy) / K.fy * depth_m, depth_m], axis=-1)
    return p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


def _colour_clusters(rgb: np.ndarray, tol: float, min_share: float) -> int:
    """How many distinct colours (greedy clusters `tol` wide) cover `min_share` each."""
    colours, counts = np.unique(np.round(rgb).astype(int), axis=0, return_counts=True)
    centres, sizes = [], []
    for i in np.argsort(-counts):
        d = [np.linalg.norm(colours[i] - c) for c in centres]
        if d and min(d) <= tol:
            sizes[int(np.argmin(d))] += counts[i]
        else:
            centres.append(colours[i])
            sizes.append(counts[i])
    return sum(s >= min_share * counts.sum() for s in sizes)


# ---------------------------------------------------------------- the knob
def test_parse_names_effects_and_refuses_unknown_ones():
    assert Realism.parse("off") == Realism.OFF == Realism()
    assert Realism.parse(" ON ") == Realism.ON
    assert all(getattr(Realism.ON, e) for e in EFFECTS)
    assert Realism.parse("print,sensor") == Realism(print=True, sensor=True)
    assert Realism.parse("library") == Realism(library=True) and Realism.ON.library
    assert str(Realism(print=True, sensor=True)) == "print,sensor"
    assert str(Realism.ON) == "on" and str(Realism.OFF) == "off"
    for bad, name in (("print,shadows", "'shadows'"), ("on,print", "'on'"), ("", "''")):
        with pytest.raises(ValueError, match=name):
            Realism.parse(bad)


def test_cli_flag_refuses_an_unknown_effect(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "table", "--realism", "print,glare"])
    assert exc.value.code == EXIT_CONFIG
    assert "unknown realism effect 'glare'" in capsys.readouterr().err


# ---------------------------------------------------------------- off: bit-identical
@pytest.mark.parametrize("key", list(FRAMES_BEFORE_THE_KNOB),
                         ids=lambda k: f"system{k[0]}-s{k[1]}-seed{k[2]}")
def test_realism_off_renders_the_frames_of_before(key):
    n, scenario, seed, intrinsics = key
    spec = _spec(n, intrinsics)
    default = _capture(make_world(scenario, seed), spec, n, seed)
    off = _capture(make_world(scenario, seed, Realism.OFF), spec, n, seed)
    train = _capture(make_world(scenario, seed, Realism.OFF, split="train"), spec, n, seed)
    assert _digest(*default) == _digest(*off) == _digest(*train)
    assert _digest(*off) in FRAMES_BEFORE_THE_KNOB[key]


@pytest.mark.parametrize("key", list(FRAMES_BEFORE_THE_LIBRARY),
                         ids=lambda k: f"system{k[0]}-s{k[1]}-seed{k[2]}")
def test_library_off_renders_the_realism_frames_of_before(key):
    n, scenario, seed, intrinsics = key
    frame = _capture(make_world(scenario, seed, ALL_BUT_LIBRARY), _spec(n, intrinsics), n, seed)
    assert _digest(*frame) in FRAMES_BEFORE_THE_LIBRARY[key]


def test_realism_keeps_the_objects_where_they_stand():
    """The effects draw from their own streams after the layout: same objects, same poses
    (all but `library`, which changes the unseen objects only: not scenario 6's blocks)."""
    for scenario, knob in ((2, ALL_BUT_LIBRARY), (6, Realism.ON)):
        off, on = make_world(scenario, 4), make_world(scenario, 4, knob)
        assert [o.kind for o in off.objects] == [o.kind for o in on.objects]
        for a, b in zip(off.objects, on.objects):
            np.testing.assert_array_equal(a.T_base_obj, b.T_base_obj)
        assert off.realism == Realism.OFF and on.realism == knob


def test_each_effect_draws_from_its_own_stream():
    """Switching one effect on does not change what another one draws."""
    alone = make_world(3, 2, Realism(table=True))
    with_others = make_world(3, 2, Realism(table=True, print=True, background=True))
    a, b = alone.static[0].surface, with_others.static[0].surface
    assert a.base_rgb == b.base_rgb and np.array_equal(a.fine, b.fine)


def test_same_seed_same_frame():
    for n, intrinsics in ((2, D455_SMALL), (1, AINSTEC_SMALL)):
        spec = _spec(n, intrinsics)
        first = _capture(make_world(3, 5, Realism.ON), spec, n, seed=5)
        again = _capture(make_world(3, 5, Realism.ON), spec, n, seed=5)
        other = _capture(make_world(3, 6, Realism.ON), spec, n, seed=6)
        assert _digest(*first) == _digest(*again) != _digest(*other)


# ---------------------------------------------------------------- scene effects
def test_print_gives_an_object_several_colours():
    """With print on, a block's pixels show several inks over its base colour. Dividing by
    the frame without print cancels the shading, so each colour is one cluster."""
    spec = _spec(1, AINSTEC_MEDIUM, noise_free=True)
    off_frame, labels = _capture(make_world(1, 0), spec, 1)
    on_frame, on_labels = _capture(make_world(1, 0, Realism(print=True)), spec, 1)
    np.testing.assert_array_equal(labels, on_labels)
    counts_on, counts_off = [], []
    for obj_id in np.unique(labels[labels >= 0]):
        px = labels == obj_id
        base = np.maximum(off_frame.color[px].astype(float), 1.0)
        for frame, counts in ((on_frame, counts_on), (off_frame, counts_off)):
            albedo = 100.0 * frame.color[px].astype(float) / base  # % of the unprinted colour
            counts.append(_colour_clusters(albedo, tol=20, min_share=0.03))
    assert len(counts_on) >= 5
    assert counts_off == [1] * len(counts_off)
    assert min(counts_on) >= 2 and np.mean(np.array(counts_on) >= 3) >= 0.5, counts_on


def test_one_colour_scenes_share_a_colour():
    """About one scene in three has all its objects in one colour (or two near-identical
    ones); the others keep distinct colours."""
    def spread(world):
        rgb = np.array([o.color_rgb for o in world.objects], float)
        return max(np.linalg.norm(a - b) for a in rgb for b in rgb)

    spreads = [spread(make_world(3, seed, Realism(one_colour=True))) for seed in range(12)]
    shared = [s <= 25.0 for s in spreads]
    assert 2 <= sum(shared) <= 8, spreads
    assert max(spread(make_world(3, seed)) for seed in range(12)) > 100.0
    # The rendered objects of a one-colour scene share a hue.
    world = make_world(3, shared.index(True), Realism(one_colour=True))
    frame, labels = _capture(world, _spec(2, D455_MEDIUM, noise_free=True), 2)
    hues = []
    for obj_id in np.unique(labels[labels >= 0]):
        r, g, b = frame.color[labels == obj_id].mean(axis=0) / 255.0
        hues.append(colorsys.rgb_to_hsv(r, g, b))
    h, s, _ = np.array(hues).T
    assert np.all(s < 0.08) or np.ptp(np.unwrap(h * 2 * np.pi)) / (2 * np.pi) < 0.04, hues


def test_table_has_random_colours_and_texture():
    spec = _spec(2, D455_MEDIUM, noise_free=True)
    off_frame, labels = _capture(make_world(1, 0), spec, 2)
    table_px = (labels == BACKGROUND_LABEL) & (off_frame.depth_m > 0)
    flat = np.all(off_frame.color == np.median(off_frame.color[table_px], axis=0), axis=-1) & table_px
    assert flat.sum() > 5000  # without the effect the table top is one colour
    on_frame, _ = _capture(make_world(1, 0, Realism(table=True)), spec, 2)
    assert len(np.unique(on_frame.color[flat], axis=0)) > 50  # grain or speckle
    bases = {make_world(1, seed, Realism(table=True)).static[0].color_rgb for seed in range(5)}
    assert len(bases) == 5


@pytest.mark.parametrize("scenario", [1, 2, 3, 4, 5, 6, "boxes"])
def test_background_structure_lies_in_free_space(scenario):
    world = world_of(scenario, 3, Realism(background=True))
    assert not physical_problems(world)
    structure = [s for s in world.static if s.kind in BACKGROUND_KINDS]
    assert {s.kind for s in structure} >= {"base_plate", "cable", "back_wall"}
    assert len({s.obj_id for s in world.static}) == len(world.static)
    for s in structure:
        hull = footprint_xy(s)
        for obj in world.objects:
            assert convex_polygon_distance(hull, footprint_xy(obj)) >= BACKGROUND_GAP_M - 1e-9


def test_background_is_labelled_background_and_partly_inside_the_pick_area():
    n, seed = 2, 1
    spec = _spec(n, D455_MEDIUM, noise_free=True)
    T = _system(n)[1]
    off_frame, off_labels = _capture(make_world(1, seed), spec, n)
    world = make_world(1, seed, Realism(background=True))
    frame, labels = _capture(world, spec, n)
    # Pixels where structure now stands in front of what was seen before.
    added = (frame.depth_m > 0) & ((off_frame.depth_m == 0) | (frame.depth_m < off_frame.depth_m - 0.002))
    assert added.sum() > 500
    assert np.all(labels[added] == BACKGROUND_LABEL)
    np.testing.assert_array_equal(labels[off_labels >= 0] >= 0, True)  # no object hidden
    p = _back_project(frame.depth_m, spec, T)[added]
    height = (p - world.table_point) @ world.table_normal
    inside = np.all((p >= PICK_MIN_M) & (p <= PICK_MAX_M), axis=1) & (height > 0.003)
    assert inside.sum() > 50 and (~inside).sum() > 50
    plate = next(s for s in world.static if s.kind == "base_plate").vertices_base()
    xy_inside = np.all((plate[:, :2] >= PICK_MIN_M[:2]) & (plate[:, :2] <= PICK_MAX_M[:2]), axis=1)
    assert xy_inside.any() and not xy_inside.all()  # the plate straddles the pick area's edge


def test_physics_sees_the_background_as_static_obstacles():
    from cell.wiring import gripper_spec_of
    from simulators.physics import MujocoPhysics

    world = make_world(1, 3, Realism(background=True))
    physics = MujocoPhysics(world, gripper_spec_of(load_system(CONFIGS / "system2.yaml")), settle=False)
    model = physics.model
    for s in (s for s in world.static if s.kind in BACKGROUND_KINDS):
        body = model.body(f"static{-s.obj_id}")
        assert model.body_dofnum[body.id] == 0  # welded to the world: static
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body.id]
        assert len(geoms) == 1 and model.geom_contype[geoms[0]] != 0  # one convex hull, colliding


def test_dataset_scenes_carry_the_effects():
    """render_scene (datasets, eval segmentation/table) labels the structure in the pick
    area background and keeps every voxel's colour from the printed surfaces."""
    spec = _spec(2, D455_MEDIUM)
    rig = CaptureRig(spec, _system(2)[1], PICK_MIN_M, PICK_MAX_M, 0.005)
    world = world_of(1, 1, Realism.ON)
    scene = render_scene(world, rig, 1)
    off = render_scene(world_of(1, 1), rig, 1)
    height = (scene["xyz"] - world.table_point) @ world.table_normal
    off_height = (off["xyz"] - world.table_point) @ world.table_normal
    raised_background = (scene["instance"] < 0) & (height > 0.006)
    assert raised_background.sum() > 3 * ((off["instance"] < 0) & (off_height > 0.006)).sum() + 10
    assert set(np.unique(scene["instance"][scene["instance"] >= 0])) == \
        set(np.unique(off["instance"][off["instance"] >= 0]))


# ---------------------------------------------------------------- sensor artefacts
def test_d455_mixed_pixels_lie_between_foreground_and_background():
    spec = _spec(2, D455_MEDIUM, noise_free=True, speckle_density=0.0, stereo_baseline_m=0.0)
    clean, _ = _capture(make_world(1, 2), spec, 2)
    frame, _ = _capture(make_world(1, 2, Realism(sensor=True)), spec, 2)
    z0, z = clean.depth_m, frame.depth_m
    changed = (z > 0) & (np.abs(z - z0) > 1e-6)
    assert changed.sum() > 30
    from scipy import ndimage
    near = ndimage.minimum_filter(np.where(z0 > 0, z0, np.inf), size=5)
    far = ndimage.maximum_filter(z0, size=5)
    assert np.all(z[changed] > near[changed] + 1e-4) and np.all(z[changed] < far[changed] - 1e-4)
    assert np.all(far[changed] - near[changed] > spec.artefacts.flying_jump_m)  # at depth edges
    off, _ = _capture(make_world(1, 2), spec, 2)
    np.testing.assert_array_equal(off.depth_m, z0)  # only the sensor effect mixes depths


def test_the_cells_veil_filter_drops_most_d455_mixed_pixels_and_little_else():
    """perception.deproject.veil_pixels as System II sets it (20°) on a full D455 twin frame
    of touching blocks (noise, edge dropouts, shadows and speckle on): most pixels more than
    4 mm off their ray's surface are dropped, and almost none of those within 2 mm of it.
    Holes beside the veils are the rule: the rule before this one (steep steps to both row or
    column neighbours) needed both neighbours' returns and dropped 18 % of them."""
    from cell.evaluate import perception_params
    from perception.deproject import veil_pixels

    P = perception_params(load_system(CONFIGS / "system2.yaml"))
    spec = _spec(2, _system(2)[0].intrinsics)  # full size: the filter's angle is per pixel
    clean_spec = _spec(2, spec.intrinsics, noise_free=True, flying_prob=0.0, speckle_density=0.0,
                       stereo_baseline_m=0.0)
    clean, _ = _capture(make_world(6, 2), clean_spec, 2)
    frame, _ = _capture(make_world(6, 2, Realism(sensor=True)), spec, 2)
    z = frame.depth_m
    off = np.abs(z - clean.depth_m)
    veil = veil_pixels(z, spec.intrinsics.K, np.radians(P.veil_angle_deg), P.veil_min_jump_m)
    mixed, true = (z > 0) & (off > 0.004), (z > 0) & (off < 0.002)
    assert P.veil_angle_deg == 20 and mixed.sum() > 1000
    assert veil[mixed].mean() > 0.5 and veil[true].mean() < 0.003


def test_occlusion_band_is_as_wide_as_the_disparity_jump():
    """A 40 px block at z_near before a wall at 0.8 m: the band the second imager cannot see
    is fx·b·(1/z_near − 1/0.8) wide, beside the block on the first imager's side (away from
    the second one); the image edge band is fx·b/z wide. Columns 100–300 hold no edge band."""
    fx, b = 640.0, 0.095
    for z_near in (0.70, 0.75):
        depth = np.full((4, 400), 0.80, np.float32)
        depth[:, 180:220] = z_near
        expected = fx * b * (1 / z_near - 1 / 0.80)
        for baseline, side in ((b, 179), (-b, 220)):
            lost = realism.occlusion_shadow(depth, fx, baseline)
            band = np.flatnonzero(lost[0, 100:300]) + 100
            assert side in band and np.ptp(band) == band.size - 1  # one run beside the block
            assert abs(band.size - expected) <= 1.0, (z_near, baseline, band.size, expected)
        edge = np.flatnonzero(realism.occlusion_shadow(depth, fx, b)[0, :100])
        assert abs(edge.size - fx * b / 0.80) <= 1.0


def test_d455_ir_shadows_fall_left_of_tall_objects():
    """D455 depth is the left imager's; the right imager (+x) does not see the table just
    left of a tall object: no return there, not on its right."""
    spec = _spec(2, D455_MEDIUM, noise_free=True, speckle_density=0.0, flying_prob=0.0)
    clean, labels = _capture(make_world(3, 0), spec, 2)
    frame, _ = _capture(make_world(3, 0, Realism(sensor=True)), spec, 2)
    lost = (clean.depth_m > 0) & (frame.depth_m == 0)
    obj = labels >= 0
    left_of_obj = lost & np.any([np.roll(obj, -k, axis=1) for k in (1, 2, 3)], axis=0)
    right_of_obj = lost & np.any([np.roll(obj, k, axis=1) for k in (1, 2, 3)], axis=0)
    assert left_of_obj.sum() > 40 and left_of_obj.sum() > 5 * right_of_obj.sum()


def test_d455_speckle_drops_small_clusters():
    spec = _spec(2, D455_MEDIUM, noise_free=True, flying_prob=0.0, stereo_baseline_m=0.0)
    clean, _ = _capture(make_world(1, 0), spec, 2)
    frame, _ = _capture(make_world(1, 0, Realism(sensor=True)), spec, 2)
    lost = (clean.depth_m > 0) & (frame.depth_m == 0)
    assert 0.0005 < lost.mean() < 0.02


def test_ainstec_loses_returns_on_a_dark_object_not_on_a_bright_one():
    spec = _spec(1, AINSTEC_MEDIUM, noise_free=True)
    lost_share = {}
    for sensor in (False, True):
        world = make_world(1, 0, Realism(sensor=sensor))
        dark, bright = world.objects[0], world.objects[1]
        dark.color_rgb, bright.color_rgb = (20, 20, 22), (230, 230, 225)
        dark.gloss = bright.gloss = 0.0
        frame, labels = _capture(world, spec, 1)
        for obj in (dark, bright):
            px = labels == obj.obj_id
            assert px.sum() > 200
            lost_share[sensor, obj is dark] = float(np.mean(frame.depth_m[px] == 0))
    assert lost_share[True, True] > 0.9 and lost_share[True, False] < 0.02
    assert lost_share[False, True] < 0.02 and lost_share[False, False] < 0.02


def test_specular_highlight_loses_the_return_on_glossy_surfaces_only():
    spec, T = _system(1)
    art = spec.artefacts
    camera = T[:3, 3].astype(np.float32)
    projector = (T[:3, :3] @ np.asarray(art.projector_offset_m)).astype(np.float32) + camera
    mirror_point = np.array([[*((camera + projector) / 2)[:2], 0.0]], np.float32)  # under both
    up = np.array([[0.0, 0.0, 1.0]], np.float32)
    tilted = np.array([[np.sin(np.radians(15)), 0.0, np.cos(np.radians(15))]], np.float32)
    lost = lambda n, g: bool(realism.specular_loss(mirror_point, n, camera, projector,  # noqa: E731
                                                   np.array([g], np.float32), art)[0])
    assert lost(up, 0.9) and not lost(up, 0.2) and not lost(tilted, 0.9)


def test_glossy_kinds_get_gloss_only_with_the_sensor_effect():
    world = make_world(3, 1, Realism(sensor=True))
    assert all(o.gloss >= 0.5 for o in world.objects if o.kind in realism.GLOSSY_KINDS)
    assert all(o.gloss == 0.0 for o in make_world(3, 1).objects)


# ---------------------------------------------------------------- camera files
def test_camera_files_carry_their_artefacts_and_the_section_is_optional():
    d455, ainstec = _system(2)[0].artefacts, _system(1)[0].artefacts
    assert d455.stereo_baseline_m == pytest.approx(0.095) and d455.flying_prob > 0
    assert d455.dark_albedo == 0.0 and d455.specular_exponent == 0.0
    assert ainstec.dark_albedo > 0 and ainstec.specular_exponent > 0 and ainstec.flying_prob == 0
    plain = dict(model="cam", resolution={"width": 64, "height": 48},
                 intrinsics={"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}, depth_range_m=[0.2, 2.0])
    assert CameraFile(**plain).artefacts.flying_prob == 0.0
    with pytest.raises(ValidationError, match="artefacts.flying_prob"):
        CameraFile(**plain, artefacts={"flying_prob": 1.5})
    with pytest.raises(ValidationError, match="artefacts.glare"):
        CameraFile(**plain, artefacts={"glare": 1.0})


def test_boxes_worlds_take_the_knob_too():
    world = make_boxes_world(2, Realism.ON)
    assert world.realism == Realism.ON and all(o.surface is not None for o in world.objects)
    assert any(s.kind == "cable" for s in world.static)
