"""Training of PolicyNet on the AiNSTEC "boxes" set (the paper trains its model on the seen
rectangular blocks of one camera, then transfers it without retraining), or with
`data.class_agnostic` on the "open" sets (configs/perception/open.yaml: background / object).

One step: `batch_scenes` scenes, augmented (crop, rotation about z, flip, scale, jitter,
feature-centre shift) → UNet →
semantic CE + offset L1 + direction loss (PointGroup), and from `score.start_step` on
ScoreNet BCE on proposals clustered from the predicted foreground (eq. 1–2) in the
original and the offset-shifted coordinates. Randomness of step s comes from the
generator seeded (seed, s), so a resumed run repeats an uninterrupted one exactly.

    python -m perception.nn.train configs/perception/boxes.yaml [--resume]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from tqdm import tqdm

from perception.clustering import pointgroup_cluster, proposals_of
from perception.dataset import (AGNOSTIC_CLASSES, BACKGROUND_INSTANCE, UNSEEN_LABEL, DatasetError,
                                check_disjoint_seeds, load_meta, load_scene, scene_path)
from perception.errors import InvalidCheckpoint, InvalidInput
from perception.nn.losses import offset_losses, score_loss, semantic_loss
from perception.nn.model import OFFSET_UNIT_M, PolicyNet, SceneOutput, load_checkpoint
from perception.safe_yaml import YamlRefused, load_yaml_file
from perception.ssgc import foreground_mask

# The paper's protocol: the model learns from one camera (System I's AiNSTEC) only.
TRAINING_CAMERA = "ainstec_pro_l_200"
CHECKPOINT_GLOB = "ckpt_*.pt"
FINAL_MODEL = "model.pt"

PosInt = Annotated[int, Field(gt=0)]
PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DataCfg(_Strict):
    train_dir: str
    val_dir: str
    classes: list[str]  # the sets' classes (meta.json)
    # Train the semantic head on AGNOSTIC_CLASSES: every labelled object, seen or unseen,
    # is "object" (an open-world model); otherwise on `classes`, unseen objects ignored.
    class_agnostic: bool = False

    def net_classes(self) -> list[str]:
        """Names of the network's semantic outputs."""
        return list(AGNOSTIC_CLASSES) if self.class_agnostic else self.classes


class ModelCfg(_Strict):
    widths: Annotated[list[PosInt], Field(min_length=2)] = [16, 32, 48, 64]
    blocks: PosInt = 1
    voxel_size_m: PosFloat = 0.005
    backend: str = "torch"
    features: Literal["xyz", "height"] = "xyz"  # perception.nn.model.FEATURES


class AugmentCfg(_Strict):
    rotate_z: bool = True  # uniform angle about the vertical through the scene centre
    flip_prob: Fraction = 0.5  # mirror x (with the rotation: every mirror image)
    scale: Annotated[float, Field(ge=0, lt=0.5)] = 0.05  # uniform in [1 − scale, 1 + scale]
    jitter_m: NonNeg = 0.001  # Gaussian σ per point and axis
    # A real pick area can be larger than the twins' crop and hold objects at its edge; the
    # twins' scenes never have objects within ~7 cm of the crop's edge. With these the net
    # cannot learn "near the crop's edge, or far from its centre = background":
    crop_prob: Fraction = 0.0  # odds that a scene is cut to a smaller box (objects cut too)
    crop_margin_m: NonNeg = 0.0  # each side of that box moves in by up to this
    centre_shift_m: NonNeg = 0.0  # x, y features taken about a point up to this off the centre


class LossCfg(_Strict):
    semantic: NonNeg = 1.0
    offset_l1: NonNeg = 1.0
    offset_dir: NonNeg = 1.0
    score: NonNeg = 1.0


class ScoreCfg(_Strict):
    start_step: Annotated[int, Field(ge=0)] = 0  # ScoreNet trains once the mask is usable
    cluster_radius_m: PosFloat = 0.0075  # original coordinates (what the detector uses)
    shift_radius_m: PosFloat = 0.0075  # offset-shifted coordinates p + o
    min_points: PosInt = 10
    max_proposals: PosInt = 64  # per scene; a random subset beyond


class TrainCfg(_Strict):
    seed: int = 0
    epochs: PosFloat  # schedule length: ceil(epochs · n_train / batch_scenes) steps
    batch_scenes: PosInt = 2
    lr: PosFloat = 0.002
    lr_final_fraction: Fraction = 0.05  # cosine decay to lr · this at the last step
    weight_decay: NonNeg = 0.0001
    threads: PosInt = 2
    max_minutes: PosFloat | None = None  # wall-clock cap of one invocation (then resume)
    stop_at_step: PosInt | None = None  # end this invocation at this step (then resume)
    log_every: PosInt = 20
    eval_every: PosInt = 500
    val_max_scenes: PosInt | None = None
    checkpoint_every: PosInt = 200
    keep_checkpoints: PosInt = 2
    checkpoint_dir: str


class Config(_Strict):
    data: DataCfg
    model: ModelCfg = ModelCfg()
    augment: AugmentCfg = AugmentCfg()
    loss: LossCfg = LossCfg()
    score: ScoreCfg = ScoreCfg()
    train: TrainCfg


def load_config(source: str | Path | dict) -> Config:
    """A training config from a YAML file or a dict; every problem named by key path."""
    where = "config"
    if not isinstance(source, dict):
        where = str(source)
        try:
            source = load_yaml_file(source)
        except YamlRefused as exc:
            raise InvalidInput(f"{where}: cannot read the training config ({exc})") from None
    try:
        return Config.model_validate(source)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
                             for e in exc.errors())
        raise InvalidInput(f"{where}: invalid training config: {problems}") from None


# ---------------------------------------------------------------- data
@dataclass
class Scene:
    xyz: np.ndarray  # (N, 3) float64
    semantic: np.ndarray  # (N,) int64
    instance: np.ndarray  # (N,) int64, BACKGROUND_INSTANCE for the background
    centre_shift_m: np.ndarray | None = None  # (2,) of the x, y features (augmentation)


@dataclass
class SceneSet:
    """A dataset folder, its scenes read on first use and kept; `class_agnostic`: semantic
    labels AGNOSTIC_CLASSES' (1 on every object point, UNSEEN_LABEL ones included)."""

    directory: Path
    n_scenes: int
    class_agnostic: bool = False
    _cache: dict[int, Scene] = field(default_factory=dict, init=False, repr=False)

    def scene(self, i: int) -> Scene:
        if i not in self._cache:
            s = load_scene(scene_path(self.directory, i))
            instance = s["instance"].astype(np.int64)
            semantic = ((instance != BACKGROUND_INSTANCE).astype(np.int64) if self.class_agnostic
                        else s["semantic"].astype(np.int64))
            self._cache[i] = Scene(s["xyz"].astype(np.float64), semantic, instance)
        return self._cache[i]


def open_set(directory: str | Path, classes: list[str], class_agnostic: bool = False) -> SceneSet:
    """A set of the training camera with the configured classes, or DatasetError."""
    meta = load_meta(directory)
    if meta["camera"] != TRAINING_CAMERA:
        raise DatasetError(f"{directory}: camera {meta['camera']!r}; PolicyNet trains on "
                           f"{TRAINING_CAMERA} data only (other cameras are for transfer tests)")
    if meta["classes"] != classes:
        raise DatasetError(f"{directory}: classes {meta['classes']} differ from the config's "
                           f"{classes}")
    if meta["n_scenes"] == 0:
        raise DatasetError(f"{directory}: the set holds no scenes")
    return SceneSet(Path(directory), meta["n_scenes"], class_agnostic)


def augment(scene: Scene, rng: np.random.Generator, cfg: AugmentCfg) -> Scene:
    """Random crop, rotation about z, mirror, scale (about the scene centre), jitter and
    feature-centre shift. Draws nothing for an effect that is off (crop_prob or
    centre_shift_m 0), so turning one on leaves the others' draws as they were before."""
    xyz, semantic, instance = scene.xyz, scene.semantic, scene.instance
    if cfg.crop_prob > 0 and rng.random() < cfg.crop_prob:
        lo = xyz[:, :2].min(axis=0) + rng.uniform(0.0, cfg.crop_margin_m, size=2)
        hi = xyz[:, :2].max(axis=0) - rng.uniform(0.0, cfg.crop_margin_m, size=2)
        keep = np.all((xyz[:, :2] >= lo) & (xyz[:, :2] <= hi), axis=1)
        if np.count_nonzero(keep) >= len(xyz) // 4:  # a margin too large for this scene: no cut
            xyz, semantic, instance = xyz[keep], semantic[keep], instance[keep]
    centre = xyz.mean(axis=0)
    angle = rng.uniform(0.0, 2 * math.pi) if cfg.rotate_z else 0.0
    c, s = math.cos(angle), math.sin(angle)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if rng.random() < cfg.flip_prob:
        m = m @ np.diag([-1.0, 1.0, 1.0])
    m = m * rng.uniform(1.0 - cfg.scale, 1.0 + cfg.scale)
    xyz = (xyz - centre) @ m.T + centre + rng.normal(0.0, cfg.jitter_m, size=xyz.shape)
    shift = None
    if cfg.centre_shift_m > 0:
        r, a = cfg.centre_shift_m * math.sqrt(rng.random()), rng.uniform(0.0, 2 * math.pi)
        shift = np.array([r * math.cos(a), r * math.sin(a)])  # uniform in the disc
    return Scene(xyz, semantic, instance, shift)


def instance_centres(xyz: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(N, 3) mean of each point's instance (the paper's C_i); NaN on the background."""
    out = np.full_like(xyz, np.nan)
    fg = instance != BACKGROUND_INSTANCE
    if fg.any():
        _, inv = np.unique(instance[fg], return_inverse=True)
        counts = np.bincount(inv)
        means = np.stack([np.bincount(inv, weights=xyz[fg, i]) / counts for i in range(3)], 1)
        out[fg] = means[inv]
    return out


def best_iou(proposals: list[np.ndarray], instance: np.ndarray) -> np.ndarray:
    """(K,) IoU of each proposal (point indices) with its best-overlapping instance."""
    ids, sizes = np.unique(instance[instance != BACKGROUND_INSTANCE], return_counts=True)
    out = np.zeros(len(proposals))
    for k, idx in enumerate(proposals):
        hit = instance[idx]
        hit_ids, inter = np.unique(hit[hit != BACKGROUND_INSTANCE], return_counts=True)
        if len(hit_ids):
            union = len(idx) + sizes[np.searchsorted(ids, hit_ids)] - inter
            out[k] = float(np.max(inter / union))
    return out


def score_proposals_of(out: SceneOutput, xyz: np.ndarray, cfg: ScoreCfg,
                       rng: np.random.Generator) -> list[np.ndarray]:
    """ScoreNet training proposals: PointGroup's dual set — the predicted foreground
    (eq. 1–2) clustered in the original and in the offset-shifted coordinates."""
    prob = torch.softmax(out.sem_logits.detach(), dim=1).cpu().numpy()
    fg = np.flatnonzero(foreground_mask(prob))
    if len(fg) == 0:
        return []
    p = xyz[fg]
    shifted = p + out.offset_m.detach().cpu().numpy()[fg]
    proposals = [fg[m] for coords, r in ((p, cfg.cluster_radius_m), (shifted, cfg.shift_radius_m))
                 for m in proposals_of(pointgroup_cluster(coords, r, cfg.min_points))]
    if len(proposals) > cfg.max_proposals:
        keep = np.sort(rng.choice(len(proposals), cfg.max_proposals, replace=False))
        proposals = [proposals[i] for i in keep]
    return proposals


# ---------------------------------------------------------------- evaluation
def evaluate(net: PolicyNet, scenes: SceneSet, max_scenes: int | None) -> dict:
    """Per-point foreground accuracy (eq. 1–2 against instance ≥ 0), semantic mIoU over the
    classes present in labels or predictions, and the median centre error |p + o − C| of
    the object points, over the first `max_scenes` scenes."""
    m = net.num_classes
    confusion = np.zeros((m, m), dtype=np.int64)
    n_points = n_fg_correct = 0
    errors = []
    for i in range(min(scenes.n_scenes, max_scenes or scenes.n_scenes)):
        s = scenes.scene(i)
        pred = net.predict(s.xyz)
        known = s.semantic != UNSEEN_LABEL
        confusion += np.bincount(s.semantic[known] * m + pred.sem_prob[known].argmax(1),
                                 minlength=m * m).reshape(m, m)
        fg = s.instance != BACKGROUND_INSTANCE
        n_fg_correct += int(np.count_nonzero(foreground_mask(pred.sem_prob) == fg))
        n_points += len(fg)
        centre = instance_centres(s.xyz, s.instance)
        errors.append(np.linalg.norm(s.xyz[fg] + pred.offset_m[fg] - centre[fg], axis=1))
    tp = np.diag(confusion)
    union = confusion.sum(0) + confusion.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    all_errors = np.concatenate(errors)
    return {"fg_accuracy": n_fg_correct / n_points,
            "miou": float(np.nanmean(iou)),
            "class_iou": [None if np.isnan(v) else float(v) for v in iou],
            "median_centre_error_m": float(np.median(all_errors)) if len(all_errors) else None}


# ---------------------------------------------------------------- training loop
def lr_at(step: int, total: int, cfg: TrainCfg) -> float:
    """Cosine decay from lr to lr · lr_final_fraction over the schedule."""
    f = cfg.lr_final_fraction
    return cfg.lr * (f + (1 - f) * 0.5 * (1 + math.cos(math.pi * min(step / total, 1.0))))


def batch_indices(seed: int, step: int, n: int, batch: int) -> list[int]:
    """Scenes of a step: epoch after epoch of a permutation seeded by (seed, epoch)."""
    out = []
    for slot in range(step * batch, (step + 1) * batch):
        epoch, pos = divmod(slot, n)
        out.append(int(np.random.default_rng([seed, epoch]).permutation(n)[pos]))
    return out


@contextmanager
def _reproducible(threads: int) -> Iterator[None]:
    """Fixed thread count and deterministic kernels for the run, restored afterwards (the
    settings are process-wide)."""
    threads_before = torch.get_num_threads()
    det_before = torch.are_deterministic_algorithms_enabled()
    warn_before = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(threads_before)
        torch.use_deterministic_algorithms(det_before, warn_only=warn_before)


def _checkpoints(directory: Path) -> list[Path]:
    return sorted(directory.glob(CHECKPOINT_GLOB))


def _save(net: PolicyNet, path: Path, extra: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    net.save(tmp, extra)
    os.replace(tmp, path)  # a crash mid-write never leaves a truncated checkpoint


@dataclass
class _Losses:
    """Running sums of the loss parts over one log window."""

    sums: dict[str, float] = field(default_factory=dict)
    n: int = 0

    def add(self, parts: dict[str, torch.Tensor]) -> None:
        for k, v in parts.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v.detach())
        self.n += 1

    def means(self) -> dict[str, float]:
        return {k: v / max(self.n, 1) for k, v in self.sums.items()}


def _step_losses(net: PolicyNet, scenes: list[Scene], cfg: Config,
                 rng: np.random.Generator, step: int) -> dict[str, torch.Tensor]:
    outs = net([s.xyz for s in scenes], [s.centre_shift_m for s in scenes])
    dev = outs[0].sem_logits.device
    labels = torch.from_numpy(np.concatenate([s.semantic for s in scenes])).to(dev)
    centres = np.concatenate([instance_centres(s.xyz, s.instance) for s in scenes])
    xyz = np.concatenate([s.xyz for s in scenes])
    fg = ~np.isnan(centres[:, 0])
    true_offset = torch.from_numpy(np.nan_to_num(centres - xyz).astype(np.float32)).to(dev)
    sem = semantic_loss(torch.cat([o.sem_logits for o in outs]), labels, UNSEEN_LABEL)
    l1, direction = offset_losses(torch.cat([o.offset_m for o in outs]), true_offset,
                                  torch.from_numpy(fg).to(dev), OFFSET_UNIT_M)
    parts = {"sem": sem, "off": l1, "dir": direction}
    if step >= cfg.score.start_step:
        logits, ious = [], []
        for out, s in zip(outs, scenes):
            props = score_proposals_of(out, s.xyz, cfg.score, rng)
            logits.append(net.proposal_logits(out.voxel_features, out.voxel_idx.cpu().numpy(),
                                              s.xyz, props))
            ious.append(best_iou(props, s.instance))
        iou = torch.from_numpy(np.concatenate(ious).astype(np.float32)).to(dev)
        parts["score"] = score_loss(torch.cat(logits), iou) if len(iou) else sem * 0.0
    w = cfg.loss
    parts["total"] = (w.semantic * sem + w.offset_l1 * l1 + w.offset_dir * direction
                      + w.score * parts.get("score", 0.0))
    return parts


def _progress(step: int, total: int, losses: dict[str, float], rate: float,
              eta_s: float) -> str:
    parts = " ".join(f"{k} {v:.3f}" for k, v in losses.items() if k != "total")
    return (f"step {step}/{total} loss {losses.get('total', float('nan')):.3f} ({parts}) "
            f"{rate:.2f} steps/s ETA {int(eta_s // 60)}:{int(eta_s % 60):02d}")


def _no_bar(total: int, desc: str, unit: str) -> tqdm:
    return tqdm(total=total, disable=True)


def train(config: str | Path | dict, resume: bool = False,
          progress_bar: Callable[[int, str, str], tqdm] | None = None) -> dict:
    """Train (or, with `resume`, continue from the latest checkpoint) and return metrics:
    step, total_steps, finished, elapsed_s, steps_per_s, train (loss parts of the last log
    window), val (`evaluate`), checkpoint and model paths. `model.pt` in the checkpoint
    dir, written when the schedule is complete, is the net for the detector.
    `progress_bar(total, desc, unit)` (cell.progress.bar): a bar over this invocation's
    steps, the loss of each log window beside it, instead of a line per log window."""
    cfg = load_config(config)
    t = cfg.train
    train_set = open_set(cfg.data.train_dir, cfg.data.classes, cfg.data.class_agnostic)
    val_set = open_set(cfg.data.val_dir, cfg.data.classes, cfg.data.class_agnostic)
    check_disjoint_seeds(cfg.data.train_dir, cfg.data.val_dir)
    ckpt_dir = Path(t.checkpoint_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    existing = _checkpoints(ckpt_dir)
    if existing and not resume:
        raise InvalidInput(f"{ckpt_dir} already holds checkpoints; pass resume=True to continue "
                           f"that run or choose another checkpoint_dir")
    total = math.ceil(t.epochs * train_set.n_scenes / t.batch_scenes)

    with _reproducible(t.threads):
        torch.manual_seed(t.seed)
        classes = cfg.data.net_classes()
        net = PolicyNet(len(classes), cfg.model.widths, cfg.model.voxel_size_m,
                        cfg.model.backend, cfg.model.blocks, cfg.model.features)
        opt = torch.optim.AdamW(net.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        step = 0
        if resume and existing:
            loaded, extra = load_checkpoint(existing[-1])
            if loaded.config() != net.config():
                raise InvalidCheckpoint(f"{existing[-1]}: model {loaded.config()} differs from "
                                        f"the config's {net.config()}")
            net.load_state_dict(loaded.state_dict())
            opt.load_state_dict(extra["optimizer"])
            torch.set_rng_state(extra["torch_rng"])
            step = int(extra["step"])
        elif resume:
            print(f"train: no checkpoint in {ckpt_dir}; starting from step 0", file=sys.stderr)

        stop = min(total, t.stop_at_step or total)
        start_step, t0 = step, time.monotonic()
        window, last = _Losses(), {}
        metrics: dict[str, Any] = {}

        def checkpoint() -> Path:
            path = ckpt_dir / f"ckpt_{step:07d}.pt"
            _save(net, path, {"step": step, "optimizer": opt.state_dict(),
                              "torch_rng": torch.get_rng_state(), "config": cfg.model_dump(),
                              "classes": classes, "val": metrics})
            for old in _checkpoints(ckpt_dir)[:-t.keep_checkpoints]:
                old.unlink()
            return path

        net.train()
        bar = (progress_bar or _no_bar)(stop - step, "train", "step")
        while step < stop:
            if t.max_minutes is not None and time.monotonic() - t0 > 60 * t.max_minutes:
                break
            rng = np.random.default_rng([t.seed, step])
            scenes = []
            for i in batch_indices(t.seed, step, train_set.n_scenes, t.batch_scenes):
                s = train_set.scene(i)
                scenes.append(augment(s, rng, cfg.augment))
            for group in opt.param_groups:
                group["lr"] = lr_at(step, total, t)
            parts = _step_losses(net, scenes, cfg, rng, step)
            opt.zero_grad(set_to_none=True)
            parts["total"].backward()
            opt.step()
            step += 1
            window.add(parts)
            bar.update()
            if step % t.log_every == 0 or step == stop:
                rate = (step - start_step) / max(time.monotonic() - t0, 1e-9)
                last = window.means()
                if progress_bar is not None:
                    bar.set_postfix(loss=f"{last['total']:.3f}")
                else:
                    print(_progress(step, total, last, rate, (stop - step) / max(rate, 1e-9)),
                          file=sys.stderr, flush=True)
                window = _Losses()
            if step % t.eval_every == 0 and step < stop:
                metrics = evaluate(net, val_set, t.val_max_scenes)
                net.train()
                tqdm.write(f"eval step {step}: {metrics}", file=sys.stderr)  # above the bar
            if step % t.checkpoint_every == 0 and step < stop:
                checkpoint()
        bar.close()

        metrics = evaluate(net, val_set, t.val_max_scenes)
        elapsed = time.monotonic() - t0
        path = checkpoint()
        finished = step >= total
        model_path = None
        if finished:
            model_path = ckpt_dir / FINAL_MODEL
            _save(net, model_path, {"step": step, "config": cfg.model_dump(), "classes": classes,
                                    "val": metrics})
    return {"step": step, "total_steps": total, "finished": finished, "elapsed_s": elapsed,
            "steps_per_s": (step - start_step) / max(elapsed, 1e-9), "train": last,
            "val": metrics, "checkpoint": str(path),
            "model": None if model_path is None else str(model_path)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Train PolicyNet (perception/nn).")
    parser.add_argument("config", help="training YAML, e.g. configs/perception/boxes.yaml")
    parser.add_argument("--resume", action="store_true", help="continue the latest checkpoint")
    args = parser.parse_args(argv)
    print(yaml.safe_dump(train(args.config, args.resume), sort_keys=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
