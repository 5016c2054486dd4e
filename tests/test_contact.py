"""Method `cdrgp` (perception.contact): touching objects split, clean ones whole.

Synthetic box surfaces for the single cues; camera-twin scenes (scenario 1: blocks
apart, scenario 6: blocks touching side by side) of both systems for the AP50 figures,
with the ground-truth foreground and noisy ground-truth offsets standing in for the
network."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from perception.clustering import pbnet_cluster, proposals_of
from perception.contact import (UP, cdrgp_cluster, estimate_normals, is_block_row,
                                mean_shift_modes, offset_gain, orient_normals, rectangle_cut,
                                merge_occluded, region_growing, split_stacked)
from perception.dataset import class_sizes_m
from perception.errors import InvalidInput
from perception.evaluation.ap import evaluate
from perception.types import PerceptionParams, TablePlane
from cell.wiring import capture_rig_of_system as rig_of_system
from simulators.dataset import render_scene
from simulators.scenarios import make_world
from test_clustering import box_surface, same_partition

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
P = PerceptionParams()
SEEN = class_sizes_m()  # the training classes' dimensions: offsets are trusted on rows of them
NOISE_M = 0.007  # per-axis offset noise of the stand-in network


def offsets_to_centres(p: np.ndarray, truth: np.ndarray, sigma_m: float, seed: int = 0,
                       gain: float = 1.0) -> np.ndarray:
    """Offsets to each instance's centre (mean of its points) times `gain`, plus noise."""
    centres = np.stack([p[truth == k].mean(axis=0) for k in range(truth.max() + 1)])
    rng = np.random.default_rng(seed)
    return gain * (centres[truth] - p) + rng.normal(0.0, sigma_m, p.shape)


def one_segment_per_object(labels: np.ndarray, truth: np.ndarray, min_iou: float = 0.9) -> bool:
    """As many segments as objects, each object covered by one with IoU ≥ min_iou (a few
    edge points may go to the neighbour)."""
    if len(set(labels)) != len(set(truth)):
        return False
    for k in set(truth):
        best = np.bincount(labels[truth == k]).argmax()
        inter = np.count_nonzero((labels == best) & (truth == k))
        if inter / np.count_nonzero((labels == best) | (truth == k)) < min_iou:
            return False
    return True


def with_depth_noise(p: np.ndarray, sigma_m: float = 0.0007, seed: int = 1,
                     along=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Gaussian noise, on the axes `along` selects (z alone: the viewing ray of a camera
    looking straight down, which leaves the outline seen from above sharp)."""
    return p + np.random.default_rng(seed).normal(0.0, sigma_m, p.shape) * np.asarray(along)


# A 50 mm-tall block against a 25 mm one (gap 1 mm): a concave crease between them.
TALL = box_surface(0.0, 0.0, 0.025, 0.05, 0.05)
LOW = box_surface(0.026, 0.0, 0.025, 0.05, 0.025)
# The tall block hides the low block's side facing it, and vice versa up to 25 mm.
STEP = with_depth_noise(np.vstack([TALL[~((TALL[:, 0] > 0.012) & (TALL[:, 2] < 0.025))],
                                   LOW[LOW[:, 0] > 0.014]]))
STEP_TRUTH = np.r_[np.zeros(len(STEP) - np.count_nonzero(LOW[:, 0] > 0.014), int),
                   np.ones(np.count_nonzero(LOW[:, 0] > 0.014), int)]
# Two 50 × 25 × 25 blocks side by side (gap 1 mm): their union's top is one flat rectangle.
LEFT = box_surface(0.0, 0.0, 0.05, 0.025, 0.025)
RIGHT = box_surface(0.0, 0.026, 0.05, 0.025, 0.025)
# Depth noise along z: the offsets are only trusted on outlines of seen-block sizes, and
# noise across the outline would make the 50 mm sides look 53 mm.
COPLANAR = with_depth_noise(np.vstack([LEFT[LEFT[:, 1] < 0.012], RIGHT[RIGHT[:, 1] > 0.014]]),
                            along=(0.0, 0.0, 1.0))
COPLANAR_TRUTH = np.r_[np.zeros(np.count_nonzero(LEFT[:, 1] < 0.012), int),
                       np.ones(np.count_nonzero(RIGHT[:, 1] > 0.014), int)]
SINGLE = with_depth_noise(box_surface(0.0, 0.0, 0.075, 0.025, 0.025))


def test_normals_of_a_box_point_out_of_it():
    n, curvature = estimate_normals(SINGLE, P.contact_normal_k)
    faces = region_growing(SINGLE, n, curvature, P.contact_adjacency_m,
                           np.deg2rad(P.contact_angle_deg), P.contact_max_curvature)
    assert len(set(faces) - {-1}) == 5  # top and four sides
    n = orient_normals(SINGLE, n, faces, UP, P.contact_orient_radius_m)
    # A 25 mm-wide top is 5 voxels across: 25 neighbours reach over its edges, which
    # tilts the normals there (45° on the edges), but never turns them.
    top = SINGLE[:, 2] > 0.024
    assert np.all(n[top] @ UP > 0.0)
    inner = top & (np.abs(SINGLE[:, 1]) < 0.008) & (np.abs(SINGLE[:, 0]) < 0.03)
    assert np.all(n[inner] @ UP > 0.95)
    edge = top & (np.abs(SINGLE[:, 1]) > 0.01)
    assert np.median(curvature[inner]) < np.median(curvature[edge])
    face = (SINGLE[:, 0] > 0.037) & (SINGLE[:, 2] < 0.015) & (np.abs(SINGLE[:, 1]) < 0.005)
    assert np.all(n[face, 0] > 0.9)  # the +x end face: outward is +x
    face = (SINGLE[:, 1] < -0.012) & (SINGLE[:, 2] < 0.015) & (np.abs(SINGLE[:, 0]) < 0.025)
    assert np.all(n[face, 1] < -0.9)  # the −y side face: outward is −y


def test_concave_crease_splits_without_offsets():
    assert len(set(pbnet_cluster(STEP, P.pbnet_radius_m, P.d_theta, P.pbnet_min_fraction,
                                 P.pbnet_vote_radius_m))) == 1
    labels = cdrgp_cluster(STEP, None, P)
    assert one_segment_per_object(labels, STEP_TRUTH)


def test_coplanar_tops_need_the_offsets():
    # Geometry alone cannot see the seam of a flat rectangle (the known limit) ...
    assert len(set(cdrgp_cluster(COPLANAR, None, P))) == 1
    # ... the predicted centres, 25 mm apart, can.
    offsets = offsets_to_centres(COPLANAR, COPLANAR_TRUTH, NOISE_M)
    assert one_segment_per_object(cdrgp_cluster(COPLANAR, offsets, P, SEEN), COPLANAR_TRUTH)
    # Without the seen classes' sizes there is no telling a row of blocks from an unseen
    # box the offsets cut in two, so offsets are not used.
    assert len(set(cdrgp_cluster(COPLANAR, offsets, P))) == 1


# An unseen 100 × 60 × 35 box (the snack box): the block-trained offsets point at two
# "centres" on it, as they do on real unseen objects.
SNACK = with_depth_noise(box_surface(0.0, 0.0, 0.10, 0.06, 0.035))
SNACK_HALVES = (SNACK[:, 0] > 0).astype(int)


def test_offsets_do_not_cut_an_unseen_object():
    offsets = offsets_to_centres(SNACK, SNACK_HALVES, NOISE_M)
    assert set(cdrgp_cluster(SNACK, offsets, P, SEEN)) == {0}


def rectangle_grid(long_m: float, short_m: float) -> np.ndarray:
    n = [int(round(x / 0.005)) + 1 for x in (long_m, short_m)]
    g = np.stack(np.meshgrid(np.linspace(0, long_m, n[0]), np.linspace(0, short_m, n[1])), -1)
    return np.c_[g.reshape(-1, 2), np.zeros(n[0] * n[1])]


@pytest.mark.parametrize("long_m, short_m, row", [
    (0.100, 0.025, True), (0.100, 0.050, True), (0.075, 0.025, True), (0.050, 0.050, True),
    (0.100, 0.060, False), (0.080, 0.050, False), (0.060, 0.060, False),
    (0.125, 0.040, False), (0.025, 0.025, False)])
def test_block_rows_are_told_from_other_outlines(long_m, short_m, row):
    assert is_block_row(rectangle_grid(long_m, short_m), SEEN, P.contact_footprint_tol_m,
                        P.contact_row_min_fill) is row


def test_offsets_do_not_cut_a_can_lying_down():
    # 200 mm long, 50 mm across: a row of blocks seen from above, but one curved face.
    theta = np.linspace(0.0, np.pi, 16)
    x = np.linspace(-0.1, 0.1, 41)
    xx, tt = np.meshgrid(x, theta)
    can = np.stack([xx.ravel(), 0.025 * np.cos(tt).ravel(), 0.025 * (1 + np.sin(tt)).ravel()], 1)
    assert is_block_row(can, SEEN, P.contact_footprint_tol_m, P.contact_row_min_fill)
    halves = (can[:, 0] > 0).astype(int)
    assert set(cdrgp_cluster(can, offsets_to_centres(can, halves, NOISE_M), P, SEEN)) == {0}


def test_a_disc_of_block_width_is_no_block_row():
    square = rectangle_grid(0.05, 0.05)
    disc = square[np.linalg.norm(square[:, :2] - 0.025, axis=1) <= 0.025]
    assert not is_block_row(disc, SEEN, P.contact_footprint_tol_m, P.contact_row_min_fill)


# A 75 × 25 block with a 25 × 25 one against the middle of its long side, seen from
# straight above (tops only, as the AiNSTEC sees them): one flat T.
BAR = box_surface(0.0, 0.0, 0.075, 0.025, 0.025)
STEM = box_surface(0.0, 0.026, 0.025, 0.025, 0.025)
T_TOPS = with_depth_noise(np.vstack([BAR[BAR[:, 2] == 0.025], STEM[STEM[:, 2] == 0.025]]))
T_TRUTH = np.r_[np.zeros(np.count_nonzero(BAR[:, 2] == 0.025), int),
                np.ones(np.count_nonzero(STEM[:, 2] == 0.025), int)]


def test_rectangle_prior_cuts_a_t_but_not_a_rectangle():
    side = rectangle_cut(T_TOPS, P)
    assert side is not None and same_partition(side, T_TRUTH)
    assert rectangle_cut(T_TOPS[T_TRUTH == 0], P) is None


def test_coplanar_tops_of_different_sizes_split_by_shape_alone():
    assert len(set(pbnet_cluster(T_TOPS, P.pbnet_radius_m, P.d_theta, P.pbnet_min_fraction,
                                 P.pbnet_vote_radius_m))) == 1
    assert same_partition(cdrgp_cluster(T_TOPS, None, P), T_TRUTH)


@pytest.mark.parametrize("sigma_m, gain", [(0.0, 1.0), (0.007, 1.0), (0.010, 1.0),
                                           (0.007, 0.7), (0.003, 0.4), (0.003, 0.0)])
def test_a_single_block_stays_whole(sigma_m, gain):
    truth = np.zeros(len(SINGLE), int)
    offsets = offsets_to_centres(SINGLE, truth, sigma_m, gain=gain)
    assert set(cdrgp_cluster(SINGLE, offsets, P, SEEN)) == {0}


def test_short_offsets_are_ignored_not_trusted():
    # Offsets at 40 % of their length (a net on a camera it does not know) gather no
    # points, so the split falls back to geometry: coplanar tops stay merged rather than
    # every block being cut into pieces.
    offsets = offsets_to_centres(COPLANAR, COPLANAR_TRUTH, 0.003, gain=0.4)
    assert len(set(cdrgp_cluster(COPLANAR, offsets, P, SEEN))) == 1


def test_offset_gain_measures_how_far_offsets_reach():
    truth = np.zeros(len(SINGLE), int)
    for gain in (1.0, 0.5, 0.0):
        q = SINGLE + offsets_to_centres(SINGLE, truth, 0.005, gain=gain)
        assert offset_gain(SINGLE, q, truth) == pytest.approx(gain, abs=0.03)


def test_mean_shift_finds_the_predicted_centres():
    rng = np.random.default_rng(0)
    q = np.vstack([rng.normal(0, 0.003, (80, 3)), rng.normal([0.025, 0, 0], 0.003, (60, 3))])
    modes = mean_shift_modes(q, P.contact_bandwidth_m)
    assert same_partition(modes, np.r_[np.zeros(80, int), np.ones(60, int)])


def test_bad_offsets_raise():
    with pytest.raises(InvalidInput, match="offset_m"):
        cdrgp_cluster(SINGLE, np.zeros((3, 3)), P)
    with pytest.raises(InvalidInput, match="offset_m"):
        cdrgp_cluster(SINGLE, np.full(SINGLE.shape, np.nan), P)


@lru_cache(maxsize=None)
def scene(system: int, scenario: int, seed: int) -> dict:
    return render_scene(make_world(scenario, seed), rig_of_system(CONFIGS / f"system{system}.yaml"),
                        seed)


def ap50(system: int, scenario: int, seeds, method) -> float:
    """AP50 (perception.evaluation.ap) of `method(p, offsets)` on the ground-truth
    foreground; a proposal's confidence is its size (no ScoreNet here)."""
    scenes = []
    for seed in seeds:
        s = scene(system, scenario, seed)
        fg = s["instance"] >= 0
        p = s["xyz"][fg].astype(float)
        truth = np.unique(s["instance"][fg], return_inverse=True)[1]
        proposals = proposals_of(method(p, offsets_to_centres(p, truth, NOISE_M, seed)))
        scenes.append((truth, proposals, [len(x) for x in proposals]))
    return evaluate(scenes)["AP50"]


def pbnet(p, offsets):
    return pbnet_cluster(p, P.pbnet_radius_m, P.d_theta, P.pbnet_min_fraction,
                         P.pbnet_vote_radius_m)


def cdrgp(p, offsets):
    return cdrgp_cluster(p, offsets, P, SEEN)


@pytest.mark.parametrize("system", [1, 2])
def test_touching_blocks_are_split_on_both_cameras(system):
    seeds = range(4)
    # Measured: pbnet 0.17 / 0.16, cdrgp 0.46 / 0.39 (System I / II). Offsets only cut
    # segments whose outline is a row of seen blocks, so groups of blocks in an L, a T or
    # two rows stay merged where their shape cannot tell them apart (README: open items).
    assert ap50(system, 6, seeds, pbnet) < 0.3
    assert ap50(system, 6, seeds, cdrgp) >= ap50(system, 6, seeds, pbnet) + 0.2
    assert ap50(system, 1, seeds, cdrgp) == pytest.approx(1.0)


@pytest.mark.parametrize("system", [1, 2])
def test_blocks_apart_stay_whole_on_both_cameras(system):
    assert ap50(system, 1, range(3), cdrgp) == pytest.approx(1.0)


TABLE = TablePlane(UP.copy(), 0.0)
# A 50 × 25 × 25 block standing on a 75 × 50 × 25 one, flush with it on the −x and −y
# sides: those side faces are single planes over both blocks, so no crease cuts the pair.
SUPPORT = box_surface(0.0, 0.0, 0.075, 0.05, 0.025)
ON_TOP = box_surface(-0.0125, -0.0125, 0.05, 0.025, 0.025) + [0.0, 0.0, 0.025]
_covered = ((SUPPORT[:, 2] > 0.024) & (SUPPORT[:, 0] < 0.0125) & (SUPPORT[:, 1] < 0.0))
STACK = with_depth_noise(np.vstack([SUPPORT[~_covered], ON_TOP]))
STACK_TRUTH = np.r_[np.zeros(np.count_nonzero(~_covered), int), np.ones(len(ON_TOP), int)]


def test_a_flush_stack_is_cut_at_the_support_face():
    # Shape alone joins the pair through the flush side faces (the case this cue is for) ...
    assert len(set(cdrgp_cluster(STACK, None, P))) == 1
    # ... the support's top face around the upper block tells where it stands.
    assert one_segment_per_object(cdrgp_cluster(STACK, None, P, table=TABLE), STACK_TRUTH)


def cup(radius_m: float, height_m: float, floor_m: float) -> np.ndarray:
    """The surface of an open cup a camera above it sees: its wall (every 5 mm around and
    up, from the floor) and its floor (a disc sampled every 5 mm) at floor_m."""
    turns = np.arange(0.0, 2 * np.pi, 0.005 / radius_m)
    z = np.arange(floor_m + 0.0025, height_m, 0.005)
    wall = np.array([(radius_m * np.cos(t), radius_m * np.sin(t), h) for t in turns for h in z])
    g = np.arange(-radius_m, radius_m, 0.005) + 0.0025
    inner = (radius_m - 0.004) ** 2
    floor = np.array([(a, b, floor_m) for a in g for b in g if a * a + b * b < inner])
    return np.vstack([wall, floor])


def test_a_cup_floor_is_no_support():
    p = with_depth_noise(cup(0.035, 0.09, 0.006))
    n, curvature = estimate_normals(p, P.contact_normal_k)
    assert split_stacked(p, n, curvature, TABLE.height_above(p), P) is None
    # LCCP parts the floor from the wall at their concave crease; with the table known,
    # the floor (inside the wall's top view) joins it again.
    assert len(set(cdrgp_cluster(p, None, P))) == 2
    assert set(cdrgp_cluster(p, None, P, table=TABLE)) == {0}


def test_a_support_parted_by_what_stands_across_it_is_joined():
    # Two 25 mm-wide strips of a 25 mm-tall box, 40 mm apart, and a 40 mm-tall block
    # standing across the gap between them: what the camera sees of a box with a block
    # on its middle when the mask drops the points where they touch.
    left = box_surface(-0.0325, 0.0, 0.025, 0.05, 0.025)
    right = box_surface(0.0325, 0.0, 0.025, 0.05, 0.025)
    above = box_surface(0.0, 0.0, 0.03, 0.05, 0.04) + [0.0, 0.0, 0.027]
    p = np.vstack([left, right, above])
    segments = np.r_[np.zeros(len(left), int), np.ones(len(right), int),
                     np.full(len(above), 2)]
    h = TABLE.height_above(p)
    joined = merge_occluded(p, h, segments, P)
    assert joined[0] == joined[len(left)] != joined[-1]
    # Nothing above the gap, or strips of different colours: two objects.
    two = segments[:len(left) + len(right)]
    assert len(set(merge_occluded(p[:len(two)], h[:len(two)], two, P))) == 2
    chroma = np.where((segments == 0)[:, None], [0.5, 0.3, 0.2], [0.2, 0.3, 0.5])
    assert len(set(merge_occluded(p, h, segments, P, chroma))) == 3
    # A taller block standing on the table between two low ones is no object on them.
    beside = np.vstack([left, right, box_surface(0.0, 0.0, 0.03, 0.05, 0.07)])
    assert len(set(merge_occluded(beside, TABLE.height_above(beside), segments, P))) == 3


def coloured(p: np.ndarray, truth: np.ndarray, colours, seed: int = 2) -> np.ndarray:
    """Each object's colour (uint8 RGB), Lambertian-shaded by its points' facing (tops
    lit, sides at 40–70 %) and with ±2 levels of sensor noise."""
    rng = np.random.default_rng(seed)
    base = np.asarray(colours, dtype=float)[truth]
    n, _ = estimate_normals(p, P.contact_normal_k)
    shade = 0.4 + 0.6 * np.abs(n @ UP)
    return np.clip(base * shade[:, None] + rng.normal(0.0, 2.0, p.shape), 0, 255).astype(np.uint8)


def test_colour_tells_coplanar_blocks_apart_without_offsets():
    on = replace(P, contact_colour_tol=0.05)
    red_blue = coloured(COPLANAR, COPLANAR_TRUTH, [(200, 40, 40), (40, 60, 200)])
    assert one_segment_per_object(cdrgp_cluster(COPLANAR, None, on, rgb=red_blue), COPLANAR_TRUTH)
    # The same colour twice is no cue; a shaded block is still one object.
    grey = coloured(COPLANAR, COPLANAR_TRUTH, [(120, 120, 120), (120, 120, 120)])
    assert len(set(cdrgp_cluster(COPLANAR, None, on, rgb=grey))) == 1
    one = coloured(SINGLE, np.zeros(len(SINGLE), int), [(30, 160, 60)])
    assert set(cdrgp_cluster(SINGLE, None, on, rgb=one)) == {0}
    # Off (the default), colour changes nothing.
    assert P.contact_colour_tol == 0.0
    assert len(set(cdrgp_cluster(COPLANAR, None, P, rgb=red_blue))) == 1


def test_bad_colours_raise():
    with pytest.raises(InvalidInput, match="rgb"):
        cdrgp_cluster(COPLANAR, None, replace(P, contact_colour_tol=0.05), rgb=np.zeros((3, 3)))
