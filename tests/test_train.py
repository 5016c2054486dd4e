"""Training on a tiny synthetic set in the cdrgp-boxes-v1 format: learning, determinism,
resume, checkpoints, data and config checks, validation metrics."""

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.dataset import CLASSES, DatasetError, FORMAT, save_meta, save_scene, scene_path
from perception.errors import InvalidInput
from perception.nn.model import NetPrediction, PolicyNet
from perception.nn.train import (TRAINING_CAMERA, SceneSet, best_iou, evaluate, load_config,
                                 open_set, train)
from tests.conftest import CONFIGS
from tests.test_policy_net import tabletop_points

BLOCK_CLASS = CLASSES.index("block_25x25x25")


def write_set(directory: Path, seeds: list[int], camera: str = TRAINING_CAMERA) -> Path:
    """Scenes of `tabletop_points` labelled as the contract asks (one block, class
    block_25x25x25, instance 7)."""
    directory.mkdir(parents=True)
    for i, seed in enumerate(seeds):
        xyz, obj = tabletop_points(seed)
        block = obj == 0
        save_scene(scene_path(directory, i), {
            "xyz": xyz.astype(np.float32), "rgb": np.zeros((len(xyz), 3), np.uint8),
            "semantic": np.where(block, BLOCK_CLASS, 0).astype(np.int16),
            "instance": np.where(block, 7, -1).astype(np.int32),
            "table_normal": np.array([0.0, 0.0, 1.0]), "table_offset": np.array(0.0),
            "seed": np.array(seed, dtype=np.int64), "scenario": np.array(0, dtype=np.int64)})
    save_meta(directory, {"format": FORMAT, "camera": camera, "system": "configs/system1.yaml",
                          "voxel_size_m": 0.005, "classes": list(CLASSES), "kind": "boxes",
                          "seeds": seeds, "n_scenes": len(seeds)})
    return directory


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sets")
    return {"train": write_set(root / "train", [0, 1, 2]), "val": write_set(root / "val", [10])}


def config(sets: dict[str, Path], ckpt: Path, **train) -> dict:
    return {"data": {"train_dir": str(sets["train"]), "val_dir": str(sets["val"]),
                     "classes": list(CLASSES)},
            "model": {"widths": [8, 16]},
            "score": {"start_step": 2},
            # One thread: on a shared 2-core machine a second OpenMP thread stalls the
            # tiny matmuls of this test whenever another process takes its core.
            "train": {"epochs": 2, "batch_scenes": 1, "lr": 0.01, "threads": 1, "log_every": 1,
                      "eval_every": 4, "checkpoint_every": 2, "checkpoint_dir": str(ckpt),
                      **train}}


def test_a_few_steps_reduce_the_loss(sets, tmp_path, capsys):
    first = train(config(sets, tmp_path / "a", epochs=1 / 3), resume=False)["train"]
    m = train(config(sets, tmp_path / "b", epochs=8, lr=0.05), resume=False)
    assert m["step"] == m["total_steps"] == 24 and m["finished"]
    assert m["train"]["sem"] < 0.5 * first["sem"]
    assert m["train"]["off"] < 0.8 * first["off"]
    assert m["train"]["score"] > 0  # ScoreNet trained from step 2 on
    assert m["val"]["fg_accuracy"] > 0.8
    assert "step 24/24 loss" in capsys.readouterr().err


def test_resume_continues_and_matches_uninterrupted_training(sets, tmp_path):
    whole = train(config(sets, tmp_path / "whole"), resume=False)
    assert whole["step"] == 6 and Path(whole["model"]).is_file()
    part = train(config(sets, tmp_path / "split", stop_at_step=3), resume=False)
    assert part["step"] == 3 and not part["finished"] and part["model"] is None
    rest = train(config(sets, tmp_path / "split"), resume=True)
    assert rest["step"] == 6 and rest["finished"]
    a = torch.load(whole["checkpoint"], weights_only=True)
    b = torch.load(rest["checkpoint"], weights_only=True)
    assert a["extra"]["step"] == b["extra"]["step"] == 6
    assert set(a["extra"]) >= {"optimizer", "torch_rng", "config"}
    for name, tensor in a["state_dict"].items():
        assert torch.equal(tensor, b["state_dict"][name]), name
    assert a["extra"]["val"] == b["extra"]["val"]
    # Only the newest checkpoints are kept; the final model is a plain PolicyNet file.
    assert len(list((tmp_path / "split").glob("ckpt_*.pt"))) == 2
    assert isinstance(PolicyNet.load(whole["model"]), PolicyNet)


def test_refuses_to_overwrite_a_run_without_resume(sets, tmp_path):
    train(config(sets, tmp_path / "c", stop_at_step=1), resume=False)
    with pytest.raises(InvalidInput, match="resume=True"):
        train(config(sets, tmp_path / "c"), resume=False)


def test_refuses_other_cameras_and_shared_seeds(sets, tmp_path):
    d455 = write_set(tmp_path / "d455", [20], camera="realsense_d455")
    with pytest.raises(DatasetError, match="ainstec_pro_l_200 data only"):
        open_set(d455, list(CLASSES))
    overlap = write_set(tmp_path / "overlap", [2])
    bad = config(sets, tmp_path / "ck")
    bad["data"]["val_dir"] = str(overlap)
    with pytest.raises(DatasetError, match="share 1 world"):
        train(bad, resume=False)


def test_config_file_is_valid_and_problems_are_named_by_key():
    cfg = load_config(CONFIGS / "perception" / "boxes.yaml")
    assert cfg.data.classes == list(CLASSES)
    assert cfg.model.widths == [16, 32, 48, 64]
    with pytest.raises(InvalidInput, match=r"train\.lr: Input should be greater than 0"):
        load_config({"data": {"train_dir": "a", "val_dir": "b", "classes": []},
                     "train": {"epochs": 1, "checkpoint_dir": "c", "lr": -1}})
    with pytest.raises(InvalidInput, match=r"augment\.rotate: Extra inputs"):
        load_config({"data": {"train_dir": "a", "val_dir": "b", "classes": []},
                     "train": {"epochs": 1, "checkpoint_dir": "c"}, "augment": {"rotate": 1}})


def test_validation_metrics_of_a_perfect_prediction(sets, monkeypatch):
    scenes = SceneSet(sets["train"], 2)
    net = PolicyNet(len(CLASSES), widths=(8, 16))

    def oracle(xyz):
        s = next(s for s in (scenes.scene(0), scenes.scene(1)) if np.array_equal(s.xyz, xyz))
        prob = np.eye(len(CLASSES), dtype=np.float32)[s.semantic]
        centre = s.xyz[s.instance == 7].mean(0)
        offset = np.where((s.instance == 7)[:, None], centre - s.xyz, 0.0).astype(np.float32)
        return NetPrediction(prob, offset, np.zeros((len(xyz), 8), np.float32), xyz,
                             np.arange(len(xyz)))

    monkeypatch.setattr(net, "predict", oracle)
    m = evaluate(net, scenes, max_scenes=None)
    assert m["fg_accuracy"] == 1.0 and m["miou"] == 1.0
    assert m["median_centre_error_m"] == pytest.approx(0.0, abs=1e-7)
    assert m["class_iou"][0] == 1.0 and m["class_iou"][2] is None  # class 2 never occurs


def test_proposal_iou_with_the_best_instance():
    instance = np.array([-1, -1, 3, 3, 3, 3, 5, 5])
    iou = best_iou([np.array([2, 3, 4, 5]), np.array([2, 3, 6, 7]), np.array([0, 1])], instance)
    np.testing.assert_allclose(iou, [1.0, 0.5, 0.0])
