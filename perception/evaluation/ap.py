"""Class-agnostic instance-segmentation AP with the ScanNet protocol (paper "Metrics":
AP over IoU 0.5:0.95:0.05, AP50, AP25), and the paper's recognition rate.

Follows ScanNet's evaluate_semantic_instance.py with one class ("object"), per point of
the voxelised cloud:
- ground-truth instances and predictions with fewer than `min_points` points are left
  out (ScanNet's 100 vertices, here N_θ = 60); background points (instance −1) are void,
  as ScanNet's floor, walls and unlabelled vertices are;
- a prediction matches a ground truth when IoU > threshold; ground truths are visited in
  ascending id order and take the first unused matching prediction (greedy); further
  matches of the same ground truth are false positives with the lower of the two scores;
- an unmatched prediction is a false positive unless it overlaps some ground truth with
  IoU > threshold, or more than `threshold` of its points are void or in left-out
  ground truths;
- AP integrates the unsmoothed precision/recall curve over the unique scores, with the
  artificial point (recall 0, precision 1), each point weighted by half the recall span
  to its two neighbours (the convolution with [-0.5, 0, 0.5]).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from perception.errors import InvalidInput

# ScanNet's exact thresholds (the float values of np.arange, compared with IoU by ">").
OVERLAPS = np.append(np.arange(0.5, 0.95, 0.05), 0.25)
DEFAULT_MIN_POINTS = 60  # N_θ of the paper, in place of ScanNet's 100-vertex rule
RECOGNITION_IOU = 0.5

# One scene: ground-truth instance id per point (N,), -1 for background; the predicted
# masks (bool (N,) or point indices); one confidence per mask.
SceneInput = tuple[np.ndarray, Sequence[np.ndarray], Sequence[float]]


@dataclass(frozen=True)
class _Overlaps:
    """One scene reduced to counts: ground truths in ascending id order, kept predictions
    (>= min_points) in input order."""

    gt_points: np.ndarray  # (G,)
    pred_points: np.ndarray  # (P,)
    scores: np.ndarray  # (P,)
    intersection: np.ndarray  # (G, P)
    void_intersection: np.ndarray  # (P,) points of each prediction on background

    @property
    def iou(self) -> np.ndarray:
        union = self.gt_points[:, None] + self.pred_points[None, :] - self.intersection
        return self.intersection / np.maximum(union, 1)


def _as_mask(pred, n: int, where: str) -> np.ndarray:
    arr = np.asarray(pred)
    if arr.dtype == bool:
        if arr.shape != (n,):
            raise InvalidInput(f"{where}: a boolean mask must have shape ({n},), got {arr.shape}")
        return arr
    if arr.ndim != 1 or not (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
        raise InvalidInput(f"{where}: a mask must be bool (N,) or 1-D point indices, got "
                           f"{arr.dtype} {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise InvalidInput(f"{where}: point indices must lie in [0, {n}), "
                           f"got {arr.min()}..{arr.max()}")
    mask = np.zeros(n, dtype=bool)
    mask[arr.astype(np.int64)] = True
    return mask


def _overlaps(scene: SceneInput, min_points: int, where: str) -> _Overlaps:
    gt, preds, scores = scene
    gt = np.asarray(gt)
    if gt.ndim != 1 or not np.issubdtype(gt.dtype, np.integer):
        raise InvalidInput(f"{where}: gt_instance must be a 1-D integer array, "
                           f"got {gt.dtype} {gt.shape}")
    if gt.size and gt.min() < -1:
        raise InvalidInput(f"{where}: gt_instance ids must be >= -1 (-1 = background)")
    scores = np.asarray(scores, dtype=float).reshape(-1)
    if len(scores) != len(preds) or not np.isfinite(scores).all():
        raise InvalidInput(f"{where}: need one finite score per mask, "
                           f"got {len(scores)} for {len(preds)}")
    ids, column = np.unique(gt, return_inverse=True)
    has_void = bool(ids.size) and ids[0] == -1
    n_cols = len(ids)
    masks = [_as_mask(p, len(gt), f"{where}, mask {k}") for k, p in enumerate(preds)]
    kept = [k for k, m in enumerate(masks) if np.count_nonzero(m) >= min_points]
    counts = np.array([np.bincount(column[masks[k]], minlength=n_cols) for k in kept],
                      dtype=np.int64).reshape(len(kept), n_cols)
    void = counts[:, 0] if has_void else np.zeros(len(kept), dtype=np.int64)
    objects = slice(1, None) if has_void else slice(None)
    return _Overlaps(gt_points=np.bincount(column, minlength=n_cols)[objects],
                     pred_points=counts.sum(axis=1), scores=scores[kept],
                     intersection=counts[:, objects].T, void_intersection=void)


def _match(s: _Overlaps, threshold: float, min_points: int) -> tuple[list[float], list[float], int]:
    """ScanNet's assignment in one scene: scores of the true and false positives, and the
    number of kept ground truths that nothing matched."""
    iou = s.iou
    kept_gt = s.gt_points >= min_points
    used = np.zeros(len(s.scores), dtype=bool)
    tp, fp, missed = [], [], 0
    for g in np.flatnonzero(kept_gt):
        score = None
        for p in np.flatnonzero(s.intersection[g] > 0):
            if used[p] or not iou[g, p] > threshold:
                continue
            if score is None:
                score, used[p] = s.scores[p], True
            else:  # a duplicate: the lower score of the two is the false positive
                fp.append(min(score, s.scores[p]))
                score = max(score, s.scores[p])
        if score is None:
            missed += 1
        else:
            tp.append(score)
    for p in range(len(s.scores)):
        if np.any(iou[:, p] > threshold):
            continue  # a true positive, a duplicate, or the match of a left-out ground truth
        ignored = s.void_intersection[p] + s.intersection[~kept_gt, p].sum()
        if ignored / s.pred_points[p] <= threshold:
            fp.append(s.scores[p])
    return tp, fp, missed


def scannet_average_precision(y_true: np.ndarray, y_score: np.ndarray, n_missed: int) -> float:
    """ScanNet's AP of scored detections (y_true 1 = true positive, 0 = false positive)
    plus `n_missed` ground truths that no detection matched (at least one ground truth)."""
    order = np.argsort(y_score)
    y_score, y_true = np.asarray(y_score, dtype=float)[order], np.asarray(y_true, dtype=float)[order]
    cumsum = np.cumsum(y_true)
    unique_idx = np.unique(y_score, return_index=True)[1]
    n_examples = len(y_score)
    n_true = cumsum[-1] if n_examples else 0.0
    precision, recall = np.zeros(len(unique_idx) + 1), np.zeros(len(unique_idx) + 1)
    for k, idx in enumerate(unique_idx):  # operating point: keep the scores >= y_score[idx]
        below = cumsum[idx - 1] if idx > 0 else 0.0  # true positives under the cut
        tp = n_true - below
        fp = n_examples - idx - tp
        precision[k] = tp / (tp + fp)
        recall[k] = tp / (tp + below + n_missed)
    precision[-1], recall[-1] = 1.0, 0.0  # the artificial first point of the curve
    step_widths = np.convolve(np.concatenate([recall[:1], recall, [0.0]]), [-0.5, 0, 0.5], "valid")
    return float(np.dot(precision, step_widths))


def evaluate(scenes: Sequence[SceneInput], min_points: int = DEFAULT_MIN_POINTS) -> dict:
    """AP (mean over IoU 0.5:0.95:0.05), AP50, AP25 and `per_threshold` {IoU: AP} over
    all scenes. NaN when no scene holds a ground truth of min_points points; 0 when
    there is one but no prediction."""
    prepared = [_overlaps(s, min_points, f"scene {i}") for i, s in enumerate(scenes)]
    has_gt = any(np.any(s.gt_points >= min_points) for s in prepared)
    has_pred = any(len(s.scores) for s in prepared)
    per_threshold = {}
    for th in OVERLAPS:
        if not has_gt:
            ap = float("nan")
        elif not has_pred:
            ap = 0.0
        else:
            tp, fp, missed = [], [], 0
            for s in prepared:
                t, f, m = _match(s, th, min_points)
                tp += t
                fp += f
                missed += m
            ap = scannet_average_precision(np.r_[np.ones(len(tp)), np.zeros(len(fp))],
                                           np.r_[tp, fp], missed)
        per_threshold[round(float(th), 2)] = ap
    main = [v for k, v in per_threshold.items() if k != 0.25]
    return {"AP": float(np.mean(main)), "AP50": per_threshold[0.5], "AP25": per_threshold[0.25],
            "per_threshold": per_threshold}


def recognition_rate(scenes: Sequence[SceneInput], c_theta: float,
                     min_points: int = DEFAULT_MIN_POINTS) -> float:
    """Share of ground-truth objects (>= min_points points) that a prediction with score
    >= c_theta overlaps with IoU > 0.5 (paper Tab. "Recog."); NaN without ground truth."""
    found = total = 0
    for i, scene in enumerate(scenes):
        s = _overlaps(scene, min_points, f"scene {i}")
        kept_gt = s.gt_points >= min_points
        confident = s.scores >= c_theta
        hit = (s.iou[:, confident] > RECOGNITION_IOU).any(axis=1)
        found += int(np.count_nonzero(hit & kept_gt))
        total += int(np.count_nonzero(kept_gt))
    return found / total if total else float("nan")


def background_instances(scene: SceneInput, c_theta: float,
                         min_points: int = DEFAULT_MIN_POINTS) -> int:
    """Predictions of one scene with score >= c_theta (and >= min_points points) that lie
    on the background: more than half of their points are ground-truth background (the
    table, or structure such as a base plate, cables or a wall). ScanNet's AP leaves them
    out as void, yet a cell would try to grasp each one."""
    s = _overlaps(scene, min_points, "scene")
    on_void = s.void_intersection > 0.5 * s.pred_points
    return int(np.count_nonzero(on_void & (s.scores >= c_theta)))
