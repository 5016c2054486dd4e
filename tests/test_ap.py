"""ScanNet-protocol AP and recognition rate on hand-built scenes with hand-derived answers.

Notation of the derivations (ScanNet's evaluate_semantic_instance.py): the detections are
sorted by score; operating point k keeps the scores >= the k-th unique score, giving
(P_k, R_k); one last artificial point (P = 1, R = 0) is appended. With r = [R_0, R_0, R_1,
..., R_K, 0], point k is weighted by w_k = (r[k] - r[k+2]) / 2 and AP = sum_k P_k w_k.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.errors import InvalidInput
from perception.evaluation import background_instances, evaluate, recognition_rate
from perception.evaluation.ap import OVERLAPS, scannet_average_precision

MAIN = [round(float(t), 2) for t in OVERLAPS if not math.isclose(t, 0.25)]


def scene(sizes: dict[int, int], n_background: int = 100) -> np.ndarray:
    """gt_instance of a scene: `n_background` points of -1, then each id's points."""
    parts = [np.full(n_background, -1)] + [np.full(n, i) for i, n in sizes.items()]
    return np.concatenate(parts).astype(np.int32)


def points_of(gt: np.ndarray, label: int, take: slice = slice(None)) -> np.ndarray:
    return np.flatnonzero(gt == label)[take]


def assert_all_thresholds(result: dict, expected: float) -> None:
    assert result["per_threshold"] == pytest.approx({t: expected for t in result["per_threshold"]})
    assert result["AP"] == pytest.approx(expected)


def test_thresholds_are_scannets():
    assert len(OVERLAPS) == 10 and OVERLAPS[-1] == 0.25
    np.testing.assert_allclose(OVERLAPS[:-1], np.arange(0.5, 0.95, 0.05))
    assert MAIN == [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9]


def test_perfect_predictions_give_ap_1():
    # Two TPs (0.9, 0.8): points k=0 (both kept) P=1 R=1, k=1 P=1 R=0.5, artificial P=1 R=0.
    # r = [1, 1, 0.5, 0, 0] -> w = [0.25, 0.5, 0.25] -> AP = 1.
    gt = scene({0: 100, 1: 100})
    result = evaluate([(gt, [gt == 0, gt == 1], [0.9, 0.8])])
    assert_all_thresholds(result, 1.0)
    assert result["AP50"] == result["AP25"] == pytest.approx(1.0)


def test_one_missed_object_halves_recall():
    # One TP of two ground truths: P = [1, 1], R = [0.5, 0]; r = [0.5, 0.5, 0, 0]
    # -> w = [0.25, 0.25] -> AP = 0.5 at every threshold.
    gt = scene({0: 100, 1: 100})
    assert_all_thresholds(evaluate([(gt, [gt == 0], [0.9])]), 0.5)


def test_lower_scored_duplicate_is_a_false_positive_that_costs_nothing():
    # Object 0 is predicted twice: exactly (0.9) and by 95 of its points (IoU 0.95, 0.8).
    # The duplicate is a FP scored 0.8, below the TP: k=0 (both) P=0.5 R=1, k=1 P=1 R=1,
    # artificial P=1 R=0; r = [1, 1, 1, 0, 0] -> w = [0, 0.5, 0.5] -> AP = 1.
    gt = scene({0: 100})
    dup = points_of(gt, 0, slice(0, 95))
    assert_all_thresholds(evaluate([(gt, [gt == 0, dup], [0.9, 0.8])]), 1.0)


def test_higher_scored_duplicate_lends_its_score_to_the_true_positive():
    # ScanNet keeps the higher score for the ground truth and books the lower one as the
    # FP, so the result is the same as above whichever of the two scores higher.
    gt = scene({0: 100})
    dup = points_of(gt, 0, slice(0, 95))
    assert_all_thresholds(evaluate([(gt, [gt == 0, dup], [0.8, 0.9])]), 1.0)


def test_object_split_in_two_halves_matches_at_25_but_not_at_50():
    # 120 points split into two 60-point halves: IoU = 60/120 = 0.5 exactly.
    # IoU > 0.5 fails: no TP, two FPs, one miss -> P = R = 0 everywhere but the artificial
    # point, whose weight is (R_K-1 - 0)/2 = 0 -> AP50 = 0 and so AP = 0.
    # At 0.25 the first half is the TP (0.9) and the second a duplicate FP (0.6), as in
    # the duplicate case -> AP25 = 1.
    gt = scene({0: 120})
    halves = [points_of(gt, 0, slice(0, 60)), points_of(gt, 0, slice(60, None))]
    result = evaluate([(gt, halves, [0.9, 0.6])])
    assert result["AP50"] == 0.0 and result["AP"] == 0.0
    assert result["AP25"] == pytest.approx(1.0)


@pytest.mark.parametrize("fp_score, expected", [
    # FP above both TPs (0.95 > 0.9 > 0.5): k=0 P=2/3 R=1, k=1 P=1/2 R=1/2, k=2 P=0 R=0,
    # artificial P=1 R=0; r = [1, 1, 1/2, 0, 0, 0] -> w = [1/4, 1/2, 1/4, 0]
    # -> AP = 2/3·1/4 + 1/2·1/2 = 5/12.
    (0.95, 5 / 12),
    # FP between them (0.9 > 0.7 > 0.5): P = [2/3, 1/2, 1, 1], R = [1, 1/2, 1/2, 0];
    # r = [1, 1, 1/2, 1/2, 0, 0] -> w = [1/4, 1/4, 1/4, 1/4]
    # -> AP = (2/3 + 1/2 + 1 + 1)/4 = 19/24 (ScanNet does not make precision monotonic).
    (0.7, 19 / 24),
    # FP below both: it only lowers the precision at full recall, whose weight is 0 -> 1.
    (0.1, 1.0),
])
def test_rank_of_a_false_positive_sets_the_ap(fp_score, expected):
    # The FP takes 30 points of each object: IoU 30/130 = 0.23 with either (no match even
    # at 0.25), none of its points is void or ignored, so it is a FP at every threshold.
    gt = scene({0: 100, 1: 100})
    fp = np.r_[points_of(gt, 0, slice(0, 30)), points_of(gt, 1, slice(0, 30))]
    result = evaluate([(gt, [gt == 0, gt == 1, fp], [0.9, 0.5, fp_score])])
    assert_all_thresholds(result, expected)


def test_small_ground_truth_is_ignored_with_the_prediction_on_it():
    # Object 1 has 40 < 60 points: not a ground truth to find. The 60-point prediction on
    # its 40 points plus 20 background points matches it (IoU 40/60 = 0.67) below 0.67
    # and is 100 % void/ignored above, so it is never a FP, though it scores highest.
    gt = scene({0: 100, 1: 40})
    on_small = np.r_[points_of(gt, 1), points_of(gt, -1, slice(0, 20))]
    assert_all_thresholds(evaluate([(gt, [gt == 0, on_small], [0.9, 0.95])]), 1.0)
    # Counting it would be different: object 1 enlarged to 60 points is missed at every
    # threshold above 0.67 (recall 1/2, AP 0.5 as above when nothing else matters).
    gt60 = scene({0: 100, 1: 60})
    assert evaluate([(gt60, [gt60 == 0], [0.9])])["AP"] == pytest.approx(0.5)


def test_prediction_mostly_on_background_counts_only_at_high_thresholds():
    # 78 background points + 22 of object 0 (IoU 22/178 with it). Its void share 0.78 is
    # > IoU threshold up to 0.75 (ignored, AP 1) and <= it from 0.8 (a FP at 0.95, above
    # the TP 0.9: P = [1/2, 0, 1], R = [1, 0, 0] -> w = [1/2, 1/2, 0] -> AP = 1/4).
    # AP = (6·1 + 3·1/4)/9 = 0.75.
    gt = scene({0: 100})
    bg_pred = np.r_[points_of(gt, -1, slice(0, 78)), points_of(gt, 0, slice(0, 22))]
    result = evaluate([(gt, [gt == 0, bg_pred], [0.9, 0.95])])
    assert result["per_threshold"] == pytest.approx(
        {t: (0.25 if t >= 0.8 else 1.0) for t in result["per_threshold"]})
    assert result["AP"] == pytest.approx(0.75)


def test_predictions_below_min_points_are_dropped():
    # Three objects found exactly (0.9, 0.8, 0.7) and a 59-point FP scored 1.0 (20 + 20 + 19
    # points of the three objects, IoU <= 20/139 with each). Under min_points = 60 the FP
    # is no prediction at all -> AP 1. With min_points = 50 it is the top-ranked FP:
    # P = [3/4, 2/3, 1/2, 0, 1], R = [1, 2/3, 1/3, 0, 0]; r = [1, 1, 2/3, 1/3, 0, 0, 0]
    # -> w = [1/6, 1/3, 1/3, 1/6, 0] -> AP = 1/8 + 2/9 + 1/6 = 37/72.
    gt = scene({0: 100, 1: 100, 2: 100})
    fp = np.r_[points_of(gt, 0, slice(0, 20)), points_of(gt, 1, slice(0, 20)),
               points_of(gt, 2, slice(0, 19))]
    scenes = [(gt, [gt == 0, gt == 1, gt == 2, fp], [0.9, 0.8, 0.7, 1.0])]
    assert_all_thresholds(evaluate(scenes), 1.0)
    assert_all_thresholds(evaluate(scenes, min_points=50), 37 / 72)


def test_scenes_are_pooled_not_averaged():
    # Scene A: 2 of 2 found, scene B: 0 of 1 found. Pooled: 2 TPs, 1 miss -> P = [1, 1],
    # R = [2/3, 0] -> w = [1/3, 1/3] -> AP = 2/3 (the mean of per-scene APs would be 1/2).
    a, b = scene({0: 100, 1: 100}), scene({7: 80})
    result = evaluate([(a, [a == 0, a == 1], [0.9, 0.8]), (b, [], [])])
    assert_all_thresholds(result, 2 / 3)


def test_index_masks_equal_boolean_masks():
    gt = scene({0: 100, 1: 100})
    fp = np.r_[points_of(gt, 0, slice(0, 30)), points_of(gt, 1, slice(0, 30))]
    as_idx = evaluate([(gt, [points_of(gt, 0), points_of(gt, 1), fp], [0.9, 0.5, 0.7])])
    mask = np.zeros(len(gt), dtype=bool)
    mask[fp] = True
    as_bool = evaluate([(gt, [gt == 0, gt == 1, mask], [0.9, 0.5, 0.7])])
    assert as_idx == as_bool


def test_no_ground_truth_is_nan_and_no_prediction_is_zero():
    bg_only = scene({})
    assert math.isnan(evaluate([(bg_only, [np.arange(80)], [0.9])])["AP"])
    gt = scene({0: 100})
    result = evaluate([(gt, [], [])])
    assert result["AP"] == result["AP50"] == result["AP25"] == 0.0


def test_tied_scores_form_one_operating_point():
    # TP and FP both at 0.5: one operating point P = 1/2, R = 1, then the artificial one
    # (P = 1, R = 0); r = [1, 1, 0, 0] -> w = [1/2, 1/2] -> AP = 1/4 + 1/2 = 3/4.
    assert scannet_average_precision(np.array([1, 0]), np.array([0.5, 0.5]), 0) == pytest.approx(0.75)


def test_recognition_rate_needs_confidence_and_iou_above_half():
    # Object 0: exact, 0.9 -> recognised. Object 1: exact but 0.3 < C_theta. Object 2: half
    # of it (IoU 0.5, not > 0.5) at 0.9. Object 3 (40 points) is too small to count. -> 1/3.
    gt = scene({0: 100, 1: 100, 2: 120, 3: 40})
    preds = [gt == 0, gt == 1, points_of(gt, 2, slice(0, 60))]
    assert recognition_rate([(gt, preds, [0.9, 0.3, 0.9])], c_theta=0.5) == pytest.approx(1 / 3)
    assert recognition_rate([(gt, preds, [0.9, 0.3, 0.9])], c_theta=0.2) == pytest.approx(2 / 3)
    assert math.isnan(recognition_rate([(scene({}), [], [])], c_theta=0.5))


@pytest.mark.parametrize("bad, match", [
    ((np.zeros((4, 2), int), [], []), "1-D integer"),
    ((np.zeros(100, int), [np.ones(99, bool)], [0.5]), "shape"),
    ((np.zeros(100, int), [np.array([0, 100])], [0.5]), r"\[0, 100\)"),
    ((np.zeros(100, int), [np.arange(60)], []), "one finite score per mask"),
    ((np.zeros(100, int), [np.arange(60)], [float("nan")]), "one finite score per mask"),
    ((np.full(100, -2), [], []), ">= -1"),
])
def test_bad_input_is_refused(bad, match):
    with pytest.raises(InvalidInput, match=match):
        evaluate([bad])


def test_confident_instances_on_the_background_are_counted_though_ap_ignores_them():
    gt = scene({0: 100}, n_background=200)
    obj = points_of(gt, 0)
    plate = points_of(gt, -1, slice(0, 80))  # an "object" found on a base plate
    half = np.concatenate([points_of(gt, -1, slice(100, 140)), obj[:60]])  # 40 % background
    preds, scores = [obj, plate, half], [0.9, 0.8, 0.85]
    assert background_instances((gt, preds, scores), c_theta=0.5) == 1
    assert background_instances((gt, preds, scores), c_theta=0.81) == 0  # plate below C_θ
    assert background_instances((gt, [plate[:30]], [0.9]), c_theta=0.5, min_points=60) == 0
    # ScanNet's AP leaves the plate out as void: AP50 stays 1 with it.
    assert evaluate([(gt, [obj, plate], [0.9, 0.8])])["AP50"] == pytest.approx(1.0)
