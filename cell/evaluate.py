"""`cell eval segmentation` and `cell bench perception`: detectors on camera-twin scenes.

Test scenes use world seeds from 200000 up by default, so they never meet the training
(0..) or validation (100000..) sets of configs/perception/boxes.yaml.
"""

from __future__ import annotations

import time
from functools import lru_cache, partial
from pathlib import Path

import numpy as np

from pydantic import ValidationError

from cell.config import PerceptionCfg, SystemConfig, load_system
from cell import progress
from cell.fanout import map_ordered
from cell.viz import VizTarget, recording
from cell.wiring import T_base_cam_of, build_detector, capture_rig_of_system, pick_area_of
from perception.deproject import frame_to_cloud
from perception.errors import PerceptionError
from perception.evaluation import background_instances, evaluate, recognition_rate
from perception.types import PerceptionParams, PointCloud
from simulators.realism import Realism

TEST_SEED = 200000
CONFIGS_DIR = Path("configs")


def system_of_camera(camera: str) -> Path:
    """A system file that uses camera model `camera` (or `camera` itself when it is a file)."""
    path = Path(camera)
    if path.suffix in (".yaml", ".yml"):
        return path
    found = []
    for system in sorted(CONFIGS_DIR.glob("system*.yaml")):
        cfg = load_system(system)
        if cfg.camera.model == camera:
            return system
        found.append(cfg.camera.model)
    raise ValueError(f"no system file in {CONFIGS_DIR}/ uses camera {camera!r} (cameras there: "
                     f"{', '.join(found) or 'none'}); pass a system yaml instead")


def eval_segmentation(cfg_path: Path, method: str | None, scenario, n_scenes: int,
                      seed: int = TEST_SEED, checkpoint: str | None = None,
                      overrides: dict[str, str] | None = None,
                      realism: Realism = Realism.ON, workers: int = 1,
                      ray_address: str | None = None, viz: VizTarget | None = None) -> dict:
    """Class-agnostic AP / AP50 / AP25 (ScanNet protocol) and recognition rate of one
    detector (default: the system's) on `n_scenes` fresh scenes of `scenario`, made
    harder by `realism`; its wall-clock `ms_per_scene` apart under `timing`. `viz`: a
    Rerun recording per scene (cell.viz)."""
    method = method or load_system(cfg_path).system.perception.method
    table = eval_table([str(cfg_path)], [scenario], [method], n_scenes, seed, checkpoint,
                       overrides, realism, workers, ray_address, viz)
    return table["rows"][0] | {"timing": {"ms_per_scene": table["timing"][0]["ms_per_scene"]}}


def perception_params(cfg: SystemConfig,
                      overrides: dict[str, str] | None = None) -> PerceptionParams:
    """The system's perception parameters with `overrides` (name → value as typed on the
    command line) applied and validated as the `perception:` section is; ValueError
    naming the bad key or value."""
    section = cfg.system.perception.model_dump()
    unknown = sorted(set(overrides or {}) - set(section) - {"method", "checkpoint"})
    if unknown:
        raise ValueError(f"unknown perception parameter(s) {unknown}; see perception/types.py")
    try:
        checked = PerceptionCfg(**{**section, **(overrides or {})})
    except ValidationError as exc:
        problems = "; ".join(_override_problem(e) for e in exc.errors())
        raise ValueError(f"bad perception override: {problems}") from None
    return PerceptionParams(**checked.model_dump(exclude={"method", "checkpoint"}))


_RANGE_ERRORS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal",
                 "finite_number")


def _override_problem(err: dict) -> str:
    where = ".".join(map(str, err["loc"])) or "perception"
    if err["type"] in _RANGE_ERRORS:
        return f"{where}: {err.get('input')!r} is out of range ({err['msg']})"
    return f"{where}: {err['msg']}"


def _timed_detect(detector, frame, T_base_cam: np.ndarray, area, stages: dict) -> None:
    """Deproject + detect one frame; its per-stage wall times (ms) and the pick area's
    voxel count (the detector's own voxel cloud) appended to `stages`."""
    k = frame.intrinsics
    t0 = time.perf_counter()
    P = detector.params
    cloud = frame_to_cloud(frame.depth_m, frame.K, T_base_cam, frame.color,
                           size_px=(k.width_px, k.height_px), veil_angle_deg=P.veil_angle_deg,
                           veil_min_jump_m=P.veil_min_jump_m)
    t1 = time.perf_counter()
    detector.detect(cloud, area.min_m, area.max_m)
    t2 = time.perf_counter()
    timings = {"deproject": (t1 - t0) * 1e3, **getattr(detector, "last_timings_ms", {}),
               "total": (t2 - t0) * 1e3}
    for name, v in timings.items():
        stages.setdefault(name, []).append(v)
    stages.setdefault("voxels", []).append(len(detector.scene_cloud().p_base))


def _percentiles(stages: dict) -> dict:
    return {k: {"p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1)}
            for k, v in stages.items() if k != "voxels"}


def bench_perception(cfg_path: Path, method: str | None, n_frames: int, seed: int = TEST_SEED,
                     checkpoint: str | None = None, recording: Path | None = None,
                     recording_cfg: Path | None = None) -> dict:
    """p50/p95 wall time per perception stage over fixed camera-twin frames of scenarios
    1–6 (full-resolution depth → instances); with `recording`, also over its frames (at
    most n_frames, posed by `recording_cfg`, default the same system), timed in the same
    run with the same detector settings, and the ratio of their p50 totals."""
    from simulators.camera_twin import SimCamera
    from simulators.context import SimContext
    from simulators.scenarios import make_world
    from cell.wiring import camera_spec_of

    cfg: SystemConfig = load_system(cfg_path)
    detector = build_detector(cfg, method=method, checkpoint=checkpoint)
    area = pick_area_of(cfg)
    T_base_cam = T_base_cam_of(cfg)
    stages: dict[str, list[float]] = {}
    with progress.bar(n_frames, "bench perception", "frame") as bar:
        for i in range(n_frames):
            world = make_world(1 + i % 6, seed + i)
            with SimCamera(camera_spec_of(cfg), T_base_cam, {}, SimContext(world, seed=seed + i)) as cam:
                frame = cam.capture()
            _timed_detect(detector, frame, T_base_cam, area, stages)
            bar.update()
    out = {
        "method": method or cfg.system.perception.method, "camera": cfg.camera.model,
        "frames": n_frames, "voxels_p50": int(np.median(stages["voxels"])),
        "stages_ms": _percentiles(stages),
    }
    if recording is not None:
        from hal.cameras.recording import read_recording

        rec_cfg = load_system(recording_cfg) if recording_cfg is not None else cfg
        rec_area, rec_T = pick_area_of(rec_cfg), T_base_cam_of(rec_cfg)
        rec: dict[str, list[float]] = {}
        frames = read_recording(recording, rec_T)
        try:
            with progress.bar(n_frames, "bench perception: recording", "frame") as bar:
                for i, frame in zip(range(n_frames), frames):
                    try:
                        _timed_detect(detector, frame, rec_T, rec_area, rec)
                    except PerceptionError as exc:  # a bench times what perception accepts
                        raise ValueError(
                            f"{recording}: frame {i}: perception refuses it ({exc}); time "
                            f"frames of one camera pose, posed by their own system file "
                            f"(--recording-config, `cell calibrate-table` writes one), or "
                            f"fewer of them (--frames)") from None
                    bar.update()
        finally:
            frames.close()
        if not rec:
            raise ValueError(f"{recording} holds no frames")
        out["recording"] = {"path": str(recording), "frames": len(rec["total"]),
                            "voxels_p50": int(np.median(rec["voxels"])), "stages_ms": _percentiles(rec)}
        out["total_ratio"] = round(float(np.median(rec["total"]) / np.median(stages["total"])), 2)
    return out


def eval_table(cameras: list[str], scenarios: list, methods: list[str], n_scenes: int,
               seed: int = TEST_SEED, checkpoint: str | None = None,
               overrides: dict[str, str] | None = None,
               realism: Realism = Realism.ON, workers: int = 1,
               ray_address: str | None = None, viz: VizTarget | None = None) -> dict:
    """Every method on the same rendered scenes: `rows`, one per method × camera ×
    scenario (fields as `eval_segmentation`, plus `set`: the perception `overrides`, when
    given, and `realism`: which effects were on, default all), and `timing`, the rows'
    wall-clock `ms_per_scene` in the same order. Each scene is rendered once for all
    methods, one task per scene (cell.fanout: `workers` processes or Ray at
    `ray_address`). `viz`: a Rerun recording per scene."""
    overrides = overrides or {}
    systems = [system_of_camera(camera) for camera in cameras]
    # Checked here, before any task starts: a bad override is a ValueError of this call.
    params_of = {cfg_path: perception_params(load_system(cfg_path), overrides) for cfg_path in systems}
    jobs = [(str(cfg_path), scenario, seed + i) for cfg_path in systems for scenario in scenarios
            for i in range(n_scenes)]
    task = partial(_scene_detections, tuple(methods), checkpoint,
                   tuple(sorted(overrides.items())), realism, viz)
    scenes = iter(map_ordered(task, jobs, workers, ray_address, "eval", "scene"))
    rows, timing = [], []
    for cfg_path in systems:
        cfg, params = load_system(cfg_path), params_of[cfg_path]
        for scenario in scenarios:
            results = {m: [] for m in methods}
            times = {m: [] for m in methods}
            n_objects = 0
            for _ in range(n_scenes):
                n, gt, found = next(scenes)
                n_objects += n
                for m, (idx, scores, ms) in found.items():
                    results[m].append((gt, idx, scores))
                    times[m].append(ms)
            for m in methods:
                ap = evaluate(results[m], min_points=params.n_theta)
                rows.append({
                    "method": m, "camera": cfg.camera.model, "scenario": scenario, "seed": seed,
                    "n_scenes": n_scenes, "n_objects": n_objects,
                    "AP": round(100 * ap["AP"], 2), "AP50": round(100 * ap["AP50"], 2),
                    "AP25": round(100 * ap["AP25"], 2),
                    "recognition_rate": round(100 * recognition_rate(results[m], params.c_theta, min_points=params.n_theta), 2),
                    "background_free_scenes": round(100 * float(np.mean(
                        [background_instances(r, params.c_theta, params.n_theta) == 0
                         for r in results[m]])), 2),
                    **({"set": dict(overrides)} if overrides else {}),
                    "realism": str(realism),
                })
                timing.append({"method": m, "camera": cfg.camera.model, "scenario": scenario,
                               "ms_per_scene": round(float(np.mean(times[m])), 1)})
    return {"rows": rows, "timing": timing}


@lru_cache(maxsize=None)
def _detectors(cfg_path: str, methods: tuple[str, ...], checkpoint: str | None,
               overrides: tuple[tuple[str, str], ...]) -> tuple:
    """The capture rig, pick area, N_θ and detectors of one system, made once per process."""
    from perception.baseline import BaselineDetector
    from perception.nn import PolicyNet
    from perception.policy import PolicyDetector
    from cell.wiring import checkpoint_path

    cfg = load_system(cfg_path)
    params = perception_params(cfg, dict(overrides))
    net = None
    if any(m != "baseline" for m in methods):
        net = PolicyNet.load(checkpoint_path(cfg, checkpoint))
    detectors = {m: BaselineDetector(params) if m == "baseline" else PolicyDetector(net, params, m)
                 for m in methods}
    return capture_rig_of_system(cfg_path), pick_area_of(cfg), params.n_theta, detectors


def _scene_detections(methods: tuple[str, ...], checkpoint: str | None,
                      overrides: tuple[tuple[str, str], ...], realism: Realism,
                      viz: VizTarget | None,
                      job: tuple[str, object, int]) -> tuple[int, np.ndarray, dict]:
    """One scene of `eval_table` (a task): the objects of at least N_θ points, the
    ground-truth instances, and per method (point indices, scores, detect ms) of what it
    found; with `viz`, a Rerun recording of the scene (its own, so tasks stay apart)."""
    from simulators.dataset import render_scene, world_of

    cfg_path, scenario, scene_seed = job
    rig, area, n_theta, detectors = _detectors(cfg_path, methods, checkpoint, overrides)
    P = next(iter(detectors.values())).params  # the cell's deprojection, veils dropped
    scene = render_scene(world_of(scenario, scene_seed, realism), rig, scene_seed,
                         veil_angle_deg=P.veil_angle_deg, veil_min_jump_m=P.veil_min_jump_m)
    cloud = PointCloud(scene["xyz"].astype(np.float64), scene["rgb"])
    gt = scene["instance"].astype(np.int64)
    _, counts = np.unique(gt[gt >= 0], return_counts=True)
    found, seen = {}, {}
    for m, det in detectors.items():
        t0 = time.perf_counter()
        seen[m] = instances = det.detect(cloud, area.min_m, area.max_m)
        found[m] = ([i.point_idx for i in instances], [i.score for i in instances],
                    (time.perf_counter() - t0) * 1e3)
    if viz is not None:
        name = f"{Path(cfg_path).stem}-scenario{scenario}-seed{scene_seed}"
        with recording(viz.per_run(name), name, timeline="scene") as rec:
            rec.log_eval_scene(scene_seed, cloud, gt, seen)
    return int(np.count_nonzero(counts >= n_theta)), gt, found
