"""The open-world model's pieces: the "open" dataset kind (the scenarios mixed, realism on,
library objects of the train split), class-agnostic training, and the policy on such a
checkpoint (models/open/, `make model-open`)."""

from pathlib import Path

import numpy as np
import pytest

from cell.config import load_system
from cell.wiring import capture_rig_of_system, pick_area_of
from perception.dataset import (AGNOSTIC_CLASSES, CLASSES, OPEN_SCENARIOS, UNSEEN_LABEL,
                                DatasetError, check_disjoint_seeds, iter_scenes, load_meta,
                                open_scenario, save_meta)
from perception.errors import InvalidCheckpoint
from perception.nn import PolicyNet
from perception.nn.train import open_set, train
from perception.policy import CLOSED_SET_METHODS, PolicyDetector
from perception.types import PerceptionParams, PointCloud
from simulators import dataset
from simulators.library import LIBRARY_PREFIX, split_of
from simulators.realism import Realism
from simulators.scenarios import SCENARIOS
from tests.conftest import CONFIGS

SYSTEM1 = CONFIGS / "system1.yaml"
TRAIN_SEED, VAL_SEED = 10002, 110000  # scenarios 3, 2 and 4: unseen and library objects


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict:
    """Tiny open sets of the training camera, and the worlds their generation asked for."""
    root = tmp_path_factory.mktemp("open")
    rig = capture_rig_of_system(SYSTEM1)
    worlds = []

    def recording(kind, seed, realism=Realism.OFF, split="eval"):
        worlds.append((kind, realism, split, world_of(kind, seed, realism, split)))
        return worlds[-1][-1]

    world_of = dataset.world_of
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dataset, "world_of", recording)
        out = {name: dataset.generate_dataset(rig, str(SYSTEM1), "open", n, seed, root / name,
                                              camera_pose_jitter=True, realism=Realism.ON)
               for name, n, seed in (("train", 2, TRAIN_SEED), ("val", 1, VAL_SEED))}
    return out | {"worlds": worlds}


def test_open_worlds_mix_the_scenarios_realism_on_with_train_library_objects():
    assert set(OPEN_SCENARIOS) == set(SCENARIOS)
    seeds = range(10000, 10008)
    worlds = [dataset.world_of("open", seed, Realism.ON, "train") for seed in seeds]
    assert [w.scenario for w in worlds] == [open_scenario(s) for s in seeds]
    assert len({w.scenario for w in worlds}) >= 4
    assert all(w.realism == Realism.ON for w in worlds)
    library = [o.kind for w in worlds for o in w.objects if o.kind.startswith(LIBRARY_PREFIX)]
    assert library and all(split_of(k) == "train" for k in library)
    with pytest.raises(ValueError, match="realism"):
        dataset.world_of("open", 10000, Realism.OFF)


def test_open_sets_keep_the_format_and_their_seeds_apart(sets, tmp_path):
    assert {(k, r, s) for k, r, s, _ in sets["worlds"]} == {("open", Realism.ON, "train")}
    meta = load_meta(sets["train"])
    assert meta["kind"] == "open" and meta["classes"] == list(CLASSES) and meta["camera_pose_jitter"]
    scenes = list(iter_scenes(sets["train"]))  # checks each scene's scenario against its seed
    assert [int(s["scenario"]) for s in scenes] == [open_scenario(TRAIN_SEED + i) for i in range(2)]
    assert any((s["semantic"] == UNSEEN_LABEL).any() for s in scenes)
    check_disjoint_seeds(sets["train"], sets["val"])
    # An open scene is the world of its drawn scenario: a scenario set of that seed overlaps.
    tmp_path.joinpath("clash").mkdir()
    save_meta(tmp_path / "clash", meta | {"kind": f"scenario{open_scenario(VAL_SEED)}",
                                          "seeds": [VAL_SEED], "n_scenes": 1})
    with pytest.raises(DatasetError, match="share 1 world"):
        check_disjoint_seeds(sets["val"], tmp_path / "clash")


def test_class_agnostic_training_gives_a_checkpoint_the_policy_runs(sets, tmp_path):
    agnostic = open_set(sets["train"], list(CLASSES), class_agnostic=True)
    for i in range(agnostic.n_scenes):  # every object point is foreground, unseen ones too
        s = agnostic.scene(i)
        np.testing.assert_array_equal(s.semantic, s.instance >= 0)
    report = train({
        "data": {"train_dir": str(sets["train"]), "val_dir": str(sets["val"]),
                 "classes": list(CLASSES), "class_agnostic": True},
        # 20 steps: enough for a mask that finds objects (a higher rate collapses it to
        # all background, the table being ~90 % of the points).
        "model": {"widths": [16, 32]},
        "score": {"start_step": 4},
        "train": {"epochs": 10, "batch_scenes": 1, "lr": 0.005, "threads": 1, "log_every": 5,
                  "eval_every": 100, "checkpoint_every": 100, "checkpoint_dir": str(tmp_path)}})
    assert report["finished"] and report["train"]["score"] > 0
    net = PolicyNet.load(report["model"])
    assert net.num_classes == 2 and net.classes == list(AGNOSTIC_CLASSES)

    cfg = load_system(SYSTEM1)
    params = PerceptionParams(**cfg.system.perception.model_dump(exclude={"method", "checkpoint"}))
    scene = next(iter_scenes(sets["train"]))  # a twin capture's pick-area cloud
    area = pick_area_of(cfg)
    for method in ("pointgroup", "pbnet", "cdrgp"):
        found = PolicyDetector(net, params, method).detect(
            PointCloud(scene["xyz"].astype(float), scene["rgb"]), area.min_m, area.max_m)
        assert found, method
    for method in CLOSED_SET_METHODS:
        with pytest.raises(InvalidCheckpoint, match=rf"{Path(report['model']).name}.*{method}.*"
                                                    r"class-agnostic"):
            PolicyDetector(net, params, method)


def test_the_shipped_open_model_matches_its_card_and_is_class_agnostic():
    import hashlib
    import re

    root = Path(__file__).resolve().parents[1] / "models" / "open"
    digest = hashlib.sha256((root / "policy.pt").read_bytes()).hexdigest()
    assert re.search(rf"sha256[^\n]*{digest}", (root / "MODEL_CARD.md").read_text()), \
        "models/open/MODEL_CARD.md sha256 is stale"
    net = PolicyNet.load(root / "policy.pt")
    assert net.classes == list(AGNOSTIC_CLASSES) and net.features == "xyz"
