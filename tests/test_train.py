"""Training on a tiny synthetic set in the cdrgp-boxes-v1 format: learning, determinism,
resume, checkpoints, data and config checks, validation metrics."""

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.dataset import CLASSES, DatasetError, FORMAT, save_meta, save_scene, scene_path
from perception.errors import InvalidInput
from perception.nn.model import FEATURE_UNIT_M, NetPrediction, PolicyNet, voxelize
from perception.nn.train import (TRAINING_CAMERA, AugmentCfg, Scene, SceneSet, augment, best_iou,
                                 evaluate, load_config, open_set, train)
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


def test_crop_and_centre_shift_augmentation():
    """crop_prob/crop_margin_m cut a scene to a smaller box, labels kept with their points;
    centre_shift_m moves the point the x, y features are taken about, by at most that much
    (voxelize: features shift by −shift/FEATURE_UNIT_M, z untouched). Both off (the
    defaults): the scene keeps every point and draws as it did without the knobs."""
    xyz, obj = tabletop_points(seed=3)
    scene = Scene(xyz, np.where(obj == 0, 1, 0), np.where(obj == 0, 7, -1))
    off = AugmentCfg()
    a, b = augment(scene, np.random.default_rng(5), off), augment(scene, np.random.default_rng(5), off)
    assert a.centre_shift_m is None and len(a.xyz) == len(xyz)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    cut = AugmentCfg(crop_prob=1.0, crop_margin_m=0.03, centre_shift_m=0.15, rotate_z=False,
                     flip_prob=0.0, scale=0.0, jitter_m=0.0)
    c = augment(scene, np.random.default_rng(5), cut)
    # Every point inside the kept points' box is inside the cut box, so kept.
    lo, hi = c.xyz[:, :2].min(axis=0) - 1e-9, c.xyz[:, :2].max(axis=0) + 1e-9
    kept = np.all((xyz[:, :2] >= lo) & (xyz[:, :2] <= hi), axis=1)
    assert 0 < len(c.xyz) < len(xyz)
    np.testing.assert_allclose(c.xyz, xyz[kept], atol=1e-12)
    np.testing.assert_array_equal(c.instance, scene.instance[kept])
    np.testing.assert_array_equal(c.semantic, scene.semantic[kept])
    assert 0 < np.linalg.norm(c.centre_shift_m) <= 0.15
    plain, moved = voxelize(c.xyz, 0.005), voxelize(c.xyz, 0.005, "xyz", c.centre_shift_m)
    np.testing.assert_allclose(plain.feats[:, :2] - moved.feats[:, :2],
                               np.broadcast_to(c.centre_shift_m / FEATURE_UNIT_M, (len(plain.feats), 2)),
                               atol=1e-5)
    np.testing.assert_array_equal(plain.feats[:, 2], moved.feats[:, 2])
