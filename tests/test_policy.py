"""PolicyDetector (Alg. 1 lines 2–12) on camera-twin captures, with a test double of the
network that answers from the simulator's ground truth."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception.dataset import CLASSES, UNSEEN_LABEL
from perception.deproject import frame_to_cloud
from perception.errors import EmptyCloud, InvalidInput, PlaneNotFound
from perception.evaluation.ap import evaluate
from perception.policy import METHODS, STAGES, PolicyDetector
from perception.scoring import grasp_order
from perception.types import PerceptionParams, PointCloud
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from cell.wiring import capture_rig_of_system as rig_of_system
from simulators.dataset import render_scene
from simulators.scenarios import make_world

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PARAMS = PerceptionParams()


@dataclass
class FakePrediction:
    sem_prob: np.ndarray
    offset_m: np.ndarray
    instance: np.ndarray  # ground-truth instance of each queried point (test only)


class GroundTruthNet:
    """Test double of perception.nn.PolicyNet's predict/score_proposals API.

    Looks each queried point up in a labelled voxel scene (contract format): SoftMax 0.8
    on the true class (an unseen object's mass goes to class 1), offsets to the true
    instance centre plus Gaussian noise of `offset_sigma_m` per axis, and S_f = the IoU of
    a proposal with its best-overlapping ground-truth instance (what a ScoreNet learns)."""

    def __init__(self, scene: dict, offset_sigma_m: float = 0.007, seed: int = 0,
                 all_foreground: bool = False, max_query_m: float = 1e-5) -> None:
        self.xyz = scene["xyz"].astype(float)
        self.semantic = np.where(scene["semantic"] == UNSEEN_LABEL, 1, scene["semantic"])
        self.instance = scene["instance"].astype(np.int64)
        if all_foreground:
            self.semantic = np.maximum(self.semantic, 1)
        self.tree = cKDTree(self.xyz)
        ids = np.unique(self.instance[self.instance >= 0])
        self.centre = {i: self.xyz[self.instance == i].mean(axis=0) for i in ids}
        self.sigma, self.rng = offset_sigma_m, np.random.default_rng(seed)
        self.calls = 0
        self.max_query_m = max_query_m  # larger: the detector crops to another box

    def predict(self, xyz: np.ndarray) -> FakePrediction:
        self.calls += 1
        dist, j = self.tree.query(xyz)
        assert dist.max() < self.max_query_m, "the detector must query the scene's own voxel centroids"
        m = len(CLASSES)
        sem_prob = np.full((len(xyz), m), 0.2 / (m - 1), dtype=np.float32)
        sem_prob[np.arange(len(xyz)), self.semantic[j]] = 0.8
        inst = self.instance[j]
        centre = np.array([self.centre[i] if i >= 0 else p for i, p in zip(inst, xyz)])
        offset = centre - xyz + self.rng.normal(0.0, self.sigma, xyz.shape)
        return FakePrediction(sem_prob, offset.astype(np.float32), inst)

    def score_proposals(self, pred: FakePrediction, proposals) -> np.ndarray:
        out = []
        for idx in proposals:
            inst = pred.instance[idx]
            best = np.bincount(inst[inst >= 0]).argmax() if np.any(inst >= 0) else -1
            inter = np.count_nonzero(inst == best)
            out.append(inter / (len(idx) + np.count_nonzero(pred.instance == best) - inter)
                       if best >= 0 else 0.0)
        return np.array(out)


@lru_cache(maxsize=None)
def capture(system: int, scenario: int, seed: int):
    """(cloud, per-point ground-truth instance, labelled voxel scene, rig) of one capture:
    render_scene and the detector's cloud come from the same twin capture (same noise)."""
    rig = rig_of_system(CONFIGS / f"system{system}.yaml")
    world = make_world(scenario, seed)
    scene = render_scene(world, rig, seed)
    camera = SimCamera(rig.camera, rig.T_base_cam, {}, SimContext(world, seed=seed))
    camera.connect(1.0)
    frame, labels = camera.capture_with_labels()
    cloud = frame_to_cloud(frame.depth_m, frame.intrinsics.K, frame.T_base_cam)
    depth = frame.depth_m.reshape(-1)
    point_label = labels.reshape(-1)[np.flatnonzero((depth > 0) & np.isfinite(depth))]
    return cloud, point_label.astype(np.int64), scene, rig


def _ap50(instances, point_label) -> float:
    return evaluate([(point_label, [i.point_idx for i in instances],
                      [i.score for i in instances])])["AP50"]


@pytest.mark.parametrize("system", [1, 2])
def test_clean_scene_every_block_found_once_best_first(system):
    cloud, point_label, scene, rig = capture(system, 1, 0)
    det = PolicyDetector(GroundTruthNet(scene), PARAMS, "cdrgp")
    instances = det.detect(cloud, rig.pick_min_m, rig.pick_max_m)
    assert _ap50(instances, point_label) == pytest.approx(1.0)
    n_objects = len(np.unique(scene["instance"][scene["instance"] >= 0]))
    assert len(grasp_order(instances, PARAMS.c_theta)) == n_objects
    scores = [i.score for i in instances]
    assert scores == sorted(scores, reverse=True)
    assert [i.instance_id for i in instances] == list(range(len(instances)))
    for inst in instances:
        pts = cloud.p_base[inst.point_idx]
        assert inst.n_points == len(inst.point_idx) == len(np.unique(inst.point_idx))
        assert np.all((pts >= rig.pick_min_m) & (pts <= rig.pick_max_m))
        np.testing.assert_allclose(inst.center_base, pts.mean(axis=0))
        assert 0.0 <= inst.s_f <= 1.0 and 0.0 <= inst.h_m <= 1.0
        expected = (-1.0 if inst.n_points < PARAMS.n_theta  # eq. 5: a fragment scores −1
                    else PARAMS.alpha * inst.s_f + (1 - PARAMS.alpha) * inst.h_m)
        assert inst.score == pytest.approx(expected)
    plane = det.table_plane()
    np.testing.assert_allclose(plane.normal, scene["table_normal"], atol=2e-3)
    assert plane.offset_m == pytest.approx(float(scene["table_offset"]), abs=1e-3)
    assert set(det.last_timings_ms) == {*STAGES, "total"}
    assert all(t >= 0 for t in det.last_timings_ms.values())


def test_contact_scene_cdrgp_splits_what_pbnet_merges():
    cloud, point_label, scene, rig = capture(2, 6, 1)
    ap = {}
    for method in ("pbnet", "cdrgp"):
        det = PolicyDetector(GroundTruthNet(scene), PARAMS, method)
        ap[method] = _ap50(det.detect(cloud, rig.pick_min_m, rig.pick_max_m), point_label)
    assert ap["pbnet"] < 0.7
    assert ap["cdrgp"] >= ap["pbnet"] + 0.1


@pytest.mark.parametrize("method", METHODS)
def test_every_method_gives_valid_instances(method):
    cloud, point_label, scene, rig = capture(2, 6, 1)
    det = PolicyDetector(GroundTruthNet(scene, offset_sigma_m=0.002), PARAMS, method)
    instances = det.detect(cloud, rig.pick_min_m, rig.pick_max_m)
    assert instances
    fg_points = np.count_nonzero(point_label >= 0)
    assert sum(i.n_points for i in instances) <= 1.05 * fg_points  # NMS removed duplicates
    for inst in instances:
        assert np.all((inst.point_idx >= 0) & (inst.point_idx < len(cloud.p_base)))
        assert inst.score == -1.0 or 0.0 <= inst.score <= 1.0
    # Near-perfect offsets make the closed-set methods (shifted coordinates) exact.
    if method.startswith("closed"):
        assert _ap50(instances, point_label) >= 0.9


def test_an_instance_cut_by_a_side_of_the_pick_area_scores_minus_one():
    """side_cut_voxels = 3: a pick area whose x max runs through one block (and no other)
    makes that block's instance SC −1, a grasp the cell never tries; every other block
    keeps its SC of eq. 5. With the check off (0, the default) the cut block is scored as
    any other."""
    cloud, point_label, scene, rig = capture(1, 1, 0)
    world = make_world(1, 0)
    spans = {o.obj_id: (o.vertices_base()[:, 0].min(), o.vertices_base()[:, 0].max())
             for o in world.objects}
    cut_id, x_cut = next((i, (lo + hi) / 2) for i, (lo, hi) in spans.items()
                         if sum(a < (lo + hi) / 2 < b for a, b in spans.values()) == 1)
    pick_max = np.array([x_cut, *rig.pick_max_m[1:]])
    net = GroundTruthNet(scene, max_query_m=PARAMS.voxel_size_m)
    scores = {}
    for n in (3, 0):
        det = PolicyDetector(net, dataclasses.replace(PARAMS, side_cut_voxels=n), "cdrgp")
        for inst in det.detect(cloud, rig.pick_min_m, pick_max):
            ids, counts = np.unique(point_label[inst.point_idx], return_counts=True)
            if inst.n_points >= PARAMS.n_theta:
                scores.setdefault(n, {})[int(ids[counts.argmax()])] = inst.score
                assert inst.cut_by_side == (n > 0 and inst.score == -1.0)
    on, off = scores[3], scores[0]
    assert PARAMS.side_cut_voxels == 0  # off by default (whole cells: README)
    assert on[cut_id] == -1.0 and off[cut_id] > 0.0
    inside = [i for i, (lo, hi) in spans.items() if hi < x_cut]
    assert inside and all(on[i] == off[i] > 0.0 for i in inside)


def test_background_only_cloud_gives_no_instances_but_a_table():
    cloud, _, scene, rig = capture(2, 1, 0)
    empty = dict(scene, instance=np.full_like(scene["instance"], -1),
                 semantic=np.zeros_like(scene["semantic"]))
    det = PolicyDetector(GroundTruthNet(empty), PARAMS, "pbnet")
    assert det.detect(cloud, rig.pick_min_m, rig.pick_max_m) == []
    assert det.table_plane().normal[2] > 0.99


def test_bad_inputs_raise_specific_errors():
    cloud, _, scene, rig = capture(2, 1, 0)
    with pytest.raises(InvalidInput, match="unknown policy method"):
        PolicyDetector(GroundTruthNet(scene), PARAMS, "votenet")
    with pytest.raises(InvalidInput, match="pbnet_radius_m"):
        PolicyDetector(GroundTruthNet(scene), dataclasses.replace(PARAMS, pbnet_radius_m=0.0))
    det = PolicyDetector(GroundTruthNet(scene), PARAMS)
    with pytest.raises(PlaneNotFound):
        det.table_plane()
    with pytest.raises(InvalidInput, match="workspace box"):
        det.detect(cloud, rig.pick_max_m, rig.pick_min_m)
    with pytest.raises(EmptyCloud):
        det.detect(cloud, np.array([5.0, 5.0, 5.0]), np.array([6.0, 6.0, 6.0]))
    with pytest.raises(InvalidInput):
        det.detect(PointCloud(np.full((4, 3), np.nan)), rig.pick_min_m, rig.pick_max_m)
    with pytest.raises(InvalidInput, match="cloud.rgb"):
        PolicyDetector(GroundTruthNet(scene), PARAMS, "cdrgp").detect(
            PointCloud(cloud.p_base, np.zeros((3, 3), np.uint8)), rig.pick_min_m, rig.pick_max_m)
    everything = PolicyDetector(GroundTruthNet(scene, all_foreground=True), PARAMS)
    with pytest.raises(PlaneNotFound, match="foreground"):
        everything.detect(cloud, rig.pick_min_m, rig.pick_max_m)


def test_malformed_network_output_is_refused():
    cloud, _, scene, rig = capture(2, 1, 0)

    class ShortNet(GroundTruthNet):
        def predict(self, xyz):
            pred = super().predict(xyz)
            return FakePrediction(pred.sem_prob[1:], pred.offset_m, pred.instance)

    with pytest.raises(InvalidInput, match="network returned"):
        PolicyDetector(ShortNet(scene), PARAMS).detect(cloud, rig.pick_min_m, rig.pick_max_m)

    class WrongScores(GroundTruthNet):
        def score_proposals(self, pred, proposals):
            return np.zeros(len(proposals) + 1)

    with pytest.raises(InvalidInput, match="score_proposals"):
        PolicyDetector(WrongScores(scene), PARAMS).detect(cloud, rig.pick_min_m, rig.pick_max_m)
