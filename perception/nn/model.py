"""PolicyNet: the closed-set pipeline's network (paper "Revisiting Closed-Set 3D Object
Detection Pipeline", SSGC-Seg "SoftMax Segmentation") and its ScoreNet (S_f of eq. 5).

xyz → voxels at `voxel_size_m` → sparse UNet → per-voxel semantic logits (M classes) and
offsets to the instance centre → carried back to every input point. ScoreNet scores a
proposal from its voxels' backbone features F_b (PointGroup-style), plus its size.
Contract: docs/PERCEPTION_CONTRACTS.md "Network API".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.errors import InvalidCheckpoint, InvalidInput, checked_points
from perception.nn.sparse import SparseTensor, get_backend
from perception.nn.unet import SparseUNet

CHECKPOINT_FORMAT = "cdrgp-policynet-v1"
# Input per voxel (`features`), in decimetres so the pick area spans O(1) values: "xyz",
# centroid x, y about the scene centre and z above the table level (both shipped models);
# "height", z above the table level only, so nothing tells the net where in the scene a
# voxel lies (with x, y the open models learnt that the pick area's edges, where their
# training scenes put base plates and cables, are background, and called objects near
# the edges of a real frame's larger pick area background; README, "The open-world
# model": trained once with "height", not shipped). Geometry only: the paper
# makes rgb optional, and leaving it out keeps the net blind to camera colour differences.
FEATURES = {"xyz": 3, "height": 1}  # → input channels
FEATURE_UNIT_M = 0.1
# The offset head outputs centimetres: block offsets are O(1) cm.
OFFSET_UNIT_M = 0.01
# The table level is the mode of z on a histogram of this fraction of a voxel.
TABLE_BIN_FRACTION = 0.2
MAX_Z_BINS = 1 << 20  # a crop deeper than this many bins is not a pick-area crop
# ScoreNet descriptor scales: log10(voxel count) / 3 is 1 at 1000 voxels; extent in dm.
COUNT_LOG10_UNIT = 3.0
EXTENT_UNIT_M = 0.1
SCORE_HIDDEN = 32


@dataclass
class VoxelGrid:
    """One scene on the voxel grid."""

    coords: np.ndarray  # (V, 3) int64 ≥ 0
    voxel_of_point: np.ndarray  # (N,) int64, the voxel each input point fell in
    centroid_m: np.ndarray  # (V, 3) float64, mean of the voxel's points (input frame)
    feats: np.ndarray  # (V, FEATURES[features]) float32 network input


def table_level(z: np.ndarray, voxel_size_m: float) -> float:
    """z of the table: the mode of the points' z (the table holds most points of a
    pick-area crop), refined as the mean z within half a voxel of the mode."""
    bin_m = voxel_size_m * TABLE_BIN_FRACTION
    lo = float(z.min())
    n_bins = int((float(z.max()) - lo) / bin_m) + 1
    if n_bins > MAX_Z_BINS:
        raise InvalidInput(f"xyz spans {float(z.max()) - lo:.1f} m in z; expected a pick-area crop")
    peak = lo + (np.argmax(np.bincount(((z - lo) / bin_m).astype(np.int64))) + 0.5) * bin_m
    return float(z[np.abs(z - peak) <= voxel_size_m / 2].mean())


def voxelize(xyz: np.ndarray, voxel_size_m: float, features: str = "xyz",
             centre_shift_m: np.ndarray | None = None) -> VoxelGrid:
    """Voxel grid of a scene, with the table level mid-voxel; x, y features are taken about
    the voxels' mean x, y moved by `centre_shift_m` (training augmentation; None: not moved).

    baseline.voxel_downsample anchors its grid at the points' minimum, which is wherever
    the noise puts it; here the z origin is half a voxel below the table level, because a
    table plane lying on a voxel boundary splits into two layers and doubles the voxels.
    x and y start half a voxel below the minimum, so a cloud already thinned to one
    point per voxel of this pitch (the dataset) has its points mid-voxel too."""
    z_table = table_level(xyz[:, 2], voxel_size_m)
    origin = np.array([xyz[:, 0].min(), xyz[:, 1].min(), z_table]) - voxel_size_m / 2
    cells = np.floor((xyz - origin) / voxel_size_m).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    unique_keys, voxel_of_point = np.unique(keys, return_inverse=True)
    coords = np.stack([unique_keys // (dims[1] * dims[2]), unique_keys // dims[2] % dims[1],
                       unique_keys % dims[2]], axis=1)
    counts = np.bincount(voxel_of_point)
    centroid = np.stack([np.bincount(voxel_of_point, weights=xyz[:, i]) / counts
                         for i in range(3)], axis=1)
    # Centre on the voxels, not the points: a denser camera must not move the centre.
    centre = np.array([*centroid[:, :2].mean(axis=0), z_table])
    if centre_shift_m is not None:
        centre[:2] += centre_shift_m
    feats = ((centroid - centre) / FEATURE_UNIT_M).astype(np.float32)
    if features == "height":
        feats = np.ascontiguousarray(feats[:, 2:])
    return VoxelGrid(coords, voxel_of_point, centroid, feats)


@dataclass
class SceneOutput:
    """Training-time output for one scene (torch, on the net's device)."""

    sem_logits: torch.Tensor  # (N, M) per point
    offset_m: torch.Tensor  # (N, 3) per point, to the instance centre
    voxel_features: torch.Tensor  # (V, F) backbone features F_b
    voxel_idx: torch.Tensor  # (N,) int64 voxel of each point


@dataclass
class NetPrediction:
    """`predict()` result for N input points."""

    sem_prob: np.ndarray  # (N, M) float32 SoftMax per point
    offset_m: np.ndarray  # (N, 3) float32 vector from the point to its instance centre
    features: np.ndarray  # (N, F) float32 backbone features of the point's voxel
    xyz: np.ndarray  # (N, 3) float64 the input points
    voxel_idx: np.ndarray  # (N,) int64 the voxel of each point


def _mlp(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_channels, in_channels, bias=False),
                         nn.BatchNorm1d(in_channels), nn.ReLU(),
                         nn.Linear(in_channels, out_channels))


def _plain(value, where: str) -> None:
    """Refuse what torch.load(weights_only=True) could not read back."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise InvalidInput(f"{where}: key {k!r} is not a string or integer")
            _plain(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _plain(v, f"{where}[{i}]")
    elif not isinstance(value, (str, int, float, bool, type(None), torch.Tensor)):
        raise InvalidInput(f"{where}: {type(value).__name__} is not a plain value; use dicts, "
                           f"lists, numbers, strings or tensors")


class PolicyNet(nn.Module):
    def __init__(self, num_classes: int, widths: Sequence[int] = (16, 32, 48, 64),
                 voxel_size_m: float = 0.005, backend: str = "torch", blocks: int = 1,
                 features: str = "xyz"):
        super().__init__()
        if features not in FEATURES:
            raise InvalidInput(f"features must be one of {sorted(FEATURES)}, got {features!r}")
        if num_classes < 2:
            raise InvalidInput(f"num_classes must be ≥ 2 (background + objects), got "
                               f"{num_classes}")
        if not voxel_size_m > 0:
            raise InvalidInput(f"voxel_size_m must be > 0, got {voxel_size_m}")
        self.num_classes, self.voxel_size_m = int(num_classes), float(voxel_size_m)
        self.widths, self.blocks, self.backend = [int(w) for w in widths], int(blocks), backend
        self.features = features
        self.backbone = SparseUNet(FEATURES[features], self.widths, self.blocks,
                                   get_backend(backend))
        f = self.widths[0]
        self.sem_head = _mlp(f, self.num_classes)
        self.offset_head = _mlp(f, 3)
        # No batch norm: a scene holds a handful of proposals.
        self.score_head = nn.Sequential(nn.Linear(2 * f + 4, SCORE_HIDDEN), nn.ReLU(),
                                        nn.Linear(SCORE_HIDDEN, SCORE_HIDDEN), nn.ReLU(),
                                        nn.Linear(SCORE_HIDDEN, 1))
        # Set by load_checkpoint: the file, and the names of the semantic outputs where the
        # checkpoint records them (training does; older files hold the boxes classes).
        self.source: str | None = None
        self.classes: list[str] | None = None

    def config(self) -> dict:
        return {"num_classes": self.num_classes, "widths": list(self.widths),
                "voxel_size_m": self.voxel_size_m, "backend": self.backend, "blocks": self.blocks,
                "features": self.features}

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def forward(self, scenes: Sequence[np.ndarray],
                centre_shifts_m: Sequence[np.ndarray | None] | None = None) -> list[SceneOutput]:
        """Scenes (N_i, 3) float, run as one batch (batch index = scene position);
        `centre_shifts_m`: per scene, voxelize's centre_shift_m (training augmentation)."""
        if not scenes:
            raise InvalidInput("forward needs at least one scene")
        dev = self._device()
        clouds = [np.asarray(s, dtype=np.float64) for s in scenes]
        shifts = centre_shifts_m or [None] * len(clouds)
        grids = [voxelize(xyz, self.voxel_size_m, self.features, shift)
                 for xyz, shift in zip(clouds, shifts)]
        coords = np.concatenate([np.c_[np.full(len(g.coords), b), g.coords]
                                 for b, g in enumerate(grids)])
        x = SparseTensor(torch.from_numpy(coords).to(dev),
                         torch.from_numpy(np.concatenate([g.feats for g in grids])).to(dev))
        feats = self.backbone(x).feats
        logits = self.sem_head(feats)
        offsets = self.offset_head(feats) * OFFSET_UNIT_M
        outputs, start = [], 0
        for xyz, g in zip(clouds, grids):
            end = start + len(g.coords)
            v = torch.from_numpy(g.voxel_of_point).to(dev)
            # All points of a voxel vote for one centre, the voxel centroid's: offset of a
            # point = voxel offset + (centroid − point).
            to_centroid = torch.from_numpy(
                (g.centroid_m[g.voxel_of_point] - xyz).astype(np.float32)).to(dev)
            outputs.append(SceneOutput(logits[start:end][v], offsets[start:end][v] + to_centroid,
                                       feats[start:end], v))
            start = end
        return outputs

    @torch.no_grad()
    def predict(self, xyz: np.ndarray) -> NetPrediction:
        """Per-point SoftMax, offsets and features of one cloud (eval mode, no grad)."""
        p = checked_points(xyz, 3, "xyz")
        was_training = self.training
        self.eval()
        try:
            out = self.forward([p])[0]
        finally:
            self.train(was_training)
        return NetPrediction(
            sem_prob=torch.softmax(out.sem_logits, dim=1).float().cpu().numpy(),
            offset_m=out.offset_m.float().cpu().numpy(),
            features=out.voxel_features[out.voxel_idx].float().cpu().numpy(),
            xyz=p, voxel_idx=out.voxel_idx.cpu().numpy())

    def proposal_logits(self, voxel_features: torch.Tensor, voxel_idx: np.ndarray,
                        xyz: np.ndarray, proposals: Sequence[np.ndarray]) -> torch.Tensor:
        """ScoreNet logits (K,) of proposals (point indices) from the backbone features of
        their distinct voxels — max- and mean-pooled — and their voxel count and extent.
        Pooling over voxels rather than points keeps the score independent of how densely
        a camera samples a surface."""
        if not proposals:
            return voxel_features.new_zeros(0)
        rows, dev = [], voxel_features.device
        for idx in proposals:
            f = voxel_features[torch.from_numpy(np.unique(voxel_idx[idx])).to(dev)]
            pts = xyz[idx]
            size = [math.log10(len(f)) / COUNT_LOG10_UNIT,
                    *((pts.max(axis=0) - pts.min(axis=0)) / EXTENT_UNIT_M)]
            rows.append(torch.cat([f.amax(0), f.mean(0), f.new_tensor(size)]))
        return self.score_head(torch.stack(rows)).squeeze(1)

    @torch.no_grad()
    def score_proposals(self, pred: NetPrediction,
                        proposals: Sequence[np.ndarray]) -> np.ndarray:
        """S_f of eq. 5 for each proposal (indices into the points of `pred`), in [0, 1]."""
        n = len(pred.xyz)
        checked = []
        for i, idx in enumerate(proposals):
            a = np.asarray(idx)
            if a.ndim != 1 or len(a) == 0 or not np.issubdtype(a.dtype, np.integer):
                raise InvalidInput(f"proposal {i} must be a non-empty 1-D integer index array, "
                                   f"got {a.dtype} {a.shape}")
            if a.min() < 0 or a.max() >= n:
                raise InvalidInput(f"proposal {i} indexes outside the {n} predicted points")
            checked.append(a)
        # A voxel's features are those of any of its points; keep one point per voxel.
        voxels, first = np.unique(pred.voxel_idx, return_index=True)
        table = torch.zeros(int(voxels.max()) + 1, pred.features.shape[1])
        table[torch.from_numpy(voxels)] = torch.from_numpy(pred.features[first])
        was_training = self.training
        self.eval()
        try:
            logits = self.proposal_logits(table.to(self._device()), pred.voxel_idx, pred.xyz,
                                          checked)
        finally:
            self.train(was_training)
        return torch.sigmoid(logits).cpu().numpy().astype(np.float64)

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        """state_dict + config (+ `extra`: plain dicts/lists/numbers/strings/tensors)."""
        extra = {} if extra is None else extra
        _plain(extra, "extra")
        torch.save({"format": CHECKPOINT_FORMAT, "config": self.config(),
                    "state_dict": self.state_dict(), "extra": extra}, path)

    @classmethod
    def load(cls, path: str | Path) -> PolicyNet:
        return load_checkpoint(path)[0]


def load_checkpoint(path: str | Path) -> tuple[PolicyNet, dict]:
    """The net of a `PolicyNet.save` file (on the CPU) and its `extra` dict; loaded with
    weights_only=True, so a checkpoint cannot run code."""
    path = Path(path)
    if not path.is_file():
        raise InvalidCheckpoint(f"{path}: checkpoint not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unpickling error types
        raise InvalidCheckpoint(f"{path}: not a readable weights-only checkpoint ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise InvalidCheckpoint(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    if not all(isinstance(data.get(k), dict) for k in ("config", "state_dict", "extra")):
        raise InvalidCheckpoint(f"{path}: a {CHECKPOINT_FORMAT} checkpoint holds the mappings "
                                f"config, state_dict and extra")
    try:
        net = PolicyNet(**data["config"])
    except (TypeError, ValueError, InvalidInput) as exc:  # unknown or bad constructor arguments
        raise InvalidCheckpoint(f"{path}: stored config is not a PolicyNet's ({exc})") from None
    try:
        net.load_state_dict(data["state_dict"])
    except RuntimeError as exc:
        raise InvalidCheckpoint(f"{path}: weights do not fit the stored config ({exc})") from None
    classes = data["extra"].get("classes")
    if classes is not None and (not isinstance(classes, list) or len(classes) != net.num_classes
                                or not all(isinstance(c, str) for c in classes)):
        raise InvalidCheckpoint(f"{path}: extra.classes must name the {net.num_classes} semantic "
                                f"outputs, found {classes!r}")
    net.source, net.classes = str(path), classes
    return net, data["extra"]
