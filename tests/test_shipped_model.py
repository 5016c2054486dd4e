"""The checkpoint the systems ship with: loads safely, matches its model card, and the
`cell eval segmentation` command measures it end to end."""

import hashlib
import json
import re
import subprocess
import sys

import numpy as np
import torch

from perception.dataset import CLASSES
from perception.nn import PolicyNet
from tests.conftest import REPO

WEIGHTS = REPO / "models" / "boxes" / "policy.pt"
CARD = REPO / "models" / "boxes" / "MODEL_CARD.md"


def test_checkpoint_is_small_loads_with_weights_only_and_matches_its_card():
    assert WEIGHTS.stat().st_size <= 10 * 1024 * 1024
    torch.load(WEIGHTS, weights_only=True)  # raises if the file needed pickled code
    digest = hashlib.sha256(WEIGHTS.read_bytes()).hexdigest()
    assert re.search(rf"sha256[^\n]*{digest}", CARD.read_text()), "MODEL_CARD.md sha256 is stale"


def test_checkpoint_predicts_per_point_outputs():
    net = PolicyNet.load(WEIGHTS)
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(0.3, 0.6, (3000, 2)), np.zeros(3000)]
    block = np.c_[rng.uniform(0.44, 0.47, (400, 2)), rng.uniform(0.0, 0.025, 400)]
    pred = net.predict(np.vstack([table, block]))
    assert pred.sem_prob.shape == (3400, len(CLASSES)) and pred.offset_m.shape == (3400, 3)
    assert np.allclose(pred.sem_prob.sum(axis=1), 1.0, atol=1e-4)
    fg = pred.sem_prob[:, 1:].max(axis=1) > pred.sem_prob[:, 0]
    assert fg[:3000].mean() < 0.05 and fg[3000:].mean() > 0.5  # table vs block


def test_cli_eval_segmentation_prints_the_figures():
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "eval", "segmentation", "--method", "cdrgp",
                           "--camera", "realsense_d455", "--scenario", "1", "--scenes", "2", "--json",
                           "--realism", "off"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for key in ("AP", "AP50", "AP25", "recognition_rate", "background_free_scenes", "n_scenes",
                "n_objects"):
        assert key in result
    assert result["background_free_scenes"] == 100.0  # nothing but the table around the blocks
    assert result["timing"]["ms_per_scene"] > 0  # wall-clock, apart from the figures
    assert result["n_scenes"] == 2 and result["n_objects"] >= 8
    assert result["AP50"] >= 80.0  # clean blocks apart: the shipped model finds them
    assert result["realism"] == "off"


def test_cli_eval_runs_on_realistic_twins_by_default():
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "eval", "segmentation", "--method",
                           "baseline", "--camera", "realsense_d455", "--scenario", "3", "--scenes",
                           "1", "--json"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["realism"] == "on"


def best_iou_of(kind: str, scenario: int, seed: int, params_override: dict | None = None,
                which: int = 0, system: int = 2) -> float:
    """Best IoU of the `which`-th `kind` object of a camera-twin scene of System N
    (default II, the D455) with an instance of its detector (the shipped policy, `cdrgp`)."""
    from dataclasses import replace

    from cell.config import load_system
    from cell.wiring import capture_rig_of_system, pick_area_of
    from perception.policy import PolicyDetector
    from perception.types import PerceptionParams, PointCloud
    from simulators.dataset import render_scene, world_of

    config = REPO / "configs" / f"system{system}.yaml"
    cfg = load_system(config)
    params = PerceptionParams(**cfg.system.perception.model_dump(exclude={"method", "checkpoint"}))
    detector = PolicyDetector(PolicyNet.load(WEIGHTS), replace(params, **(params_override or {})),
                              "cdrgp")
    world = world_of(scenario, seed)
    s = render_scene(world, capture_rig_of_system(config), seed)
    obj = [o.obj_id for o in world.objects if o.kind == kind][which]
    truth = s["instance"] == obj
    area = pick_area_of(cfg)
    best = 0.0
    for inst in detector.detect(PointCloud(s["xyz"].astype(float), s["rgb"]), area.min_m,
                                area.max_m):
        mine = np.zeros(len(truth), dtype=bool)
        mine[inst.point_idx] = True
        best = max(best, np.count_nonzero(mine & truth) / np.count_nonzero(mine | truth))
    return best


def test_shipped_policy_keeps_a_bowl_whole():
    # A bowl seen from above shows its near outer wall and far inner wall, which meet only
    # along its rim. (The scene that showed contact_min_curved_edge_points at work, seed
    # 200005, lost it when the twin's bin grew and every hole of the D455 noise moved; no
    # scene of scenarios 3 and 5, seeds 200000-200029, shows it now.)
    assert best_iou_of("bowl", 5, 200001) > 0.9
    assert best_iou_of("bowl", 5, 200021) > 0.9


def test_shipped_policy_cuts_a_cylinder_off_the_arch_it_stands_on():
    # The cylinder's side is flush with the arch's front face: only the arch's top beside
    # it shows where one ends and the other begins.
    # (Colour off: the twin's hues would tell the two apart as well.)
    shape_only = {"contact_colour_tol": 0.0}
    assert best_iou_of("cylinder", 2, 200005, shape_only) > 0.5
    # Without the cue the pair is one instance, about half of it the cylinder.
    no_support = shape_only | {"contact_support_min_outside": 1.01}
    assert best_iou_of("cylinder", 2, 200005, no_support) < 0.55


def test_shipped_policy_tells_two_touching_cubes_apart_by_colour():
    # Two 25 mm cubes side by side are a 50 × 25 × 25 block to geometry and to the
    # network's offsets (one predicted centre); the old twin paints them different hues,
    # which the colour cue (off by default) reads.
    assert best_iou_of("block_25x25x25", 6, 200000, {"contact_colour_tol": 0.05}, which=2) > 0.5
    assert best_iou_of("block_25x25x25", 6, 200000, which=2) <= 0.5


def test_cli_eval_overrides_a_perception_parameter_or_names_the_bad_one():
    base = [sys.executable, "-m", "cell.cli", "eval", "segmentation", "--camera", "realsense_d455",
            "--scenario", "6", "--scenes", "1", "--json"]
    proc = subprocess.run(base + ["--set", "contact_colour_tol=0"], capture_output=True, text=True,
                          cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["set"] == {"contact_colour_tol": "0"}
    for bad, message in (("nope=1", "unknown perception parameter"),
                         ("contact_colour_tol=-1", "out of range"),
                         ("contact_colour_tol", "NAME=VALUE")):
        proc = subprocess.run(base + ["--set", bad], capture_output=True, text=True, cwd=REPO,
                              timeout=300)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_shipped_policy_joins_a_mug_floor_and_a_box_parted_by_what_stands_on_it():
    # AiNSTEC twin, looking down into a mug standing on a soap bar: LCCP parts the inner
    # floor from the wall; the floor lies inside the wall's top view.
    # (The wall alone still matches the mug at IoU 0.70; the floor was a false positive.)
    assert best_iou_of("mug", 5, 200002, which=1, system=1) > 0.9
    assert best_iou_of("mug", 5, 200002, {"contact_floor_inside": 1.01}, which=1, system=1) < 0.8
    # A soap bar across a snack box leaves two strips of the box in view.
    assert best_iou_of("snack_box", 5, 200000, system=1) > 0.5
