"""`cell eval grasping` and `cell eval table2`: whole simulated cells, episode by episode, as
the paper's Table 2 measures real ones (recognition rate and grasping rate per scenario).

An episode is one run of the cell on a fresh scene (world seed `seed + i`) until Alg. 1
ends. Per episode the first capture's scene is also labelled (simulators.dataset
render_scene on the settled world) so the detector's recognition can be scored there.
Figures over the episodes:
- recognition_rate: objects matched at IoU > 0.5 by an instance with SC >= C_θ in the first
  capture (paper "Recog.", perception.evaluation.recognition_rate);
- grasp_success: successful attempts / grasp attempts (paper "Grasp."); an attempt
  succeeds when the cell let go over the bin and the object came to rest there. An attempt
  that lifts a stacked pair lands two objects (`extra_placed`): it counts once here and
  twice in clearance;
- clearance: objects placed / objects in the scenes;
- attempts_per_object, picks_per_hour (placed per simulated hour of the runs);
- failure_reasons: a histogram of why attempts failed (object ids replaced by N).
"""

from __future__ import annotations

import json
import logging
import math
import re
import tempfile
from collections import Counter
from functools import lru_cache, partial
from pathlib import Path

import numpy as np

from cell.config import METHODS, load_system, with_cell
from cell.fanout import map_ordered
from cell.runner import RunOptions, run_cell
from cell.viz import VizTarget, observe
from cell.wiring import build_detector, build_devices, capture_rig_of_system, pick_area_of
from perception.evaluation import recognition_rate
from perception.types import PointCloud

TABLE2_SYSTEMS = {"configs/system1.yaml": (1, 2), "configs/system2.yaml": (3, 4, 5)}
FAILED = ("missed", "slipped", "dropped")


def _reason_key(outcome: str, reason: str) -> str:
    """A failure as a histogram key: numbers dropped, so "object 3 is 0.031 m ..." and
    "object 5 is 0.042 m ..." count as one kind."""
    return f"{outcome}: " + re.sub(r"\d+(\.\d+)?", "N", reason or "-")


def _first_capture_recognition(cfg_path: str, devices, detector, seed: int) -> tuple:
    """The detector on the labelled first-capture scene of this episode's (settled) world."""
    from simulators.dataset import render_scene

    cfg = load_system(cfg_path)
    P = cfg.system.perception
    scene = render_scene(devices.sim.world, capture_rig_of_system(cfg_path), seed,
                         veil_angle_deg=P.veil_angle_deg, veil_min_jump_m=P.veil_min_jump_m)
    area = pick_area_of(cfg)
    instances = detector.detect(PointCloud(scene["xyz"].astype(np.float64), scene["rgb"]),
                                area.min_m, area.max_m)
    return (scene["instance"].astype(np.int64), [i.point_idx for i in instances],
            [i.score for i in instances])


def eval_grasping(config: str, scenario: int, episodes: int, seed: int,
                  physics: str | None = None, method: str | None = None,
                  speed_factor: float = math.inf, overlap: bool = True,
                  viz: VizTarget | None = None, workers: int = 1,
                  ray_address: str | None = None) -> dict:
    """`episodes` runs of `config`'s twins on `scenario`; the figures of the module
    docstring, plus per-episode rows (`runs`) and their wall-clock times apart (`timing`,
    same order). `overlap` False: capture at home only. `viz`: a Rerun recording per
    episode (cell.viz). One task per episode (cell.fanout: `workers` processes or Ray at
    `ray_address`)."""
    if method is not None and method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    method = method or load_system(config).system.perception.method
    jobs = [(config, scenario, method, seed + i) for i in range(episodes)]
    done = list(map_ordered(partial(_episode, physics, speed_factor, overlap, viz), jobs,
                            workers, ray_address, "eval grasping", "episode"))
    return _figures(config, scenario, method, seed, physics, overlap, done)


def _episode(physics: str | None, speed_factor: float, overlap: bool, viz: VizTarget | None,
             job: tuple[str, int, str, int]) -> dict:
    """One episode (a task): the first capture's labelled scene and detections, the
    failure reasons, the episode's row and its wall-clock time."""
    config, scenario, method, s = job
    logging.getLogger("cell").setLevel(logging.ERROR)
    cfg = with_cell(load_system(config), overlap_capture=overlap)
    detector = _detector(config, method)
    devices = build_devices(cfg, sim=True, scenario=scenario, seed=s,
                            speed_factor=speed_factor, physics=physics)
    scene = _first_capture_recognition(config, devices, detector, s)
    opts = RunOptions(True, scenario, s, cfg.system.cell.max_cycles, speed_factor)
    with tempfile.TemporaryDirectory() as out:
        name = f"{Path(config).stem}-scenario{scenario}-{method}-seed{s}"
        with observe(viz and viz.per_run(name), name) as hooks:
            report = run_cell(cfg, devices, opts, Path(out), detector=detector, **hooks)
        cycles = [json.loads(x) for x in (Path(out) / "cycles.jsonl").read_text().splitlines()]
    reasons = Counter(_reason_key(c["outcome"], c.get("reason", "")) for c in cycles
                      if c.get("outcome") in FAILED)
    devices.sim.come_to_rest()  # a can still rolling in the bin counts once it rests
    # Let go over the bin (the cell's "placed") but not at rest in it at the end:
    # bounced or slid out, or still moving END_REST_MAX_S after the run ended.
    missing = report["objects_picked"] - devices.sim.objects_placed
    if missing > 0:
        reasons["placed: released over the bin, not at rest in it"] += missing
    row = {"seed": s, "objects": report["objects_total"],
           "placed": devices.sim.objects_placed, "attempts": report["attempts"],
           "successes": report["objects_picked"] - max(missing, 0),
           "sim_s": report["sim_s"], "end_state": report["end_state"]}
    return {"scene": scene, "reasons": reasons, "row": row,
            "timing": {"seed": s, "wall_s": report["wall_s"]}}


@lru_cache(maxsize=None)
def _detector(config: str, method: str):
    """The detector of an evaluation, loaded once per process."""
    return build_detector(load_system(config), method=method)


def _figures(config: str, scenario: int, method: str, seed: int, physics: str | None,
             overlap: bool, done: list[dict]) -> dict:
    """The figures of the module docstring over one cell's episodes (`_episode` results)."""
    cfg = load_system(config)
    rows = [d["row"] for d in done]
    reasons = sum((d["reasons"] for d in done), Counter())
    objects = sum(r["objects"] for r in rows)
    placed = sum(r["placed"] for r in rows)
    attempts = sum(r["attempts"] for r in rows)
    successes = sum(r["successes"] for r in rows)
    sim_s = sum(r["sim_s"] for r in rows)
    return {
        "config": config, "scenario": scenario, "episodes": len(done), "seed": seed,
        "physics": physics or cfg.system.sim.physics, "method": method, "overlap": overlap,
        "recognition_rate": _pct(recognition_rate([d["scene"] for d in done],
                                                  cfg.system.perception.c_theta,
                                                  min_points=cfg.system.perception.n_theta)),
        "grasp_success": _pct(successes / attempts if attempts else math.nan),
        "clearance": _pct(placed / objects if objects else math.nan),
        "attempts_per_object": round(attempts / objects, 3) if objects else None,
        "extra_placed": max(placed - successes, 0),
        "picks_per_hour": round(3600.0 * placed / sim_s, 1) if sim_s else None,
        "failure_reasons": dict(reasons.most_common()),
        "runs": rows,
        "timing": [d["timing"] for d in done],
    }


def _pct(x: float) -> float | None:
    return None if math.isnan(x) else round(100.0 * x, 2)


def eval_table2(episodes: int, seed: int, physics: str | None = None,
                methods: list[str] | None = None, full: bool = True,
                viz: VizTarget | None = None, workers: int = 1,
                ray_address: str | None = None) -> dict:
    """Every method on the same episodes: the paper's Table 2 cells (System I scenarios
    1-2, System II scenarios 3-5) and, with `full`, every system × scenario 1-6. One task
    per episode of every cell, as `eval_grasping`."""
    methods = methods or ["baseline", "pointgroup", "pbnet", "cdrgp"]
    grid = {c: (range(1, 7) if full else sc) for c, sc in TABLE2_SYSTEMS.items()}
    cells = [(config, scenario, method) for config, scenarios in grid.items()
             for scenario in scenarios for method in methods]
    jobs = [(*cell, seed + i) for cell in cells for i in range(episodes)]
    done = list(map_ordered(partial(_episode, physics, math.inf, True, viz), jobs, workers,
                            ray_address, "eval table2", "episode"))
    rows = [_figures(config, scenario, method, seed, physics, True,
                     done[k * episodes:(k + 1) * episodes])
            for k, (config, scenario, method) in enumerate(cells)]
    for row in rows:
        row.pop("runs")
        row.pop("timing")
    return {"episodes": episodes, "seed": seed, "physics": physics, "methods": methods,
            "paper_table2": [r for r in rows if r["scenario"] in TABLE2_SYSTEMS[r["config"]]],
            "grid": rows if full else []}


def table2_text(result: dict) -> str:
    """The paper's Table 2 layout: Recog. / Grasp. per system and scenario, one line per
    method."""
    lines = []
    for config, scenarios in TABLE2_SYSTEMS.items():
        name = "System I" if config.endswith("system1.yaml") else "System II"
        head = " | ".join(f"S{s} Recog. | S{s} Grasp." for s in scenarios)
        lines.append(f"| {name} | {head} |")
        lines.append("|---" * (1 + 2 * len(scenarios)) + "|")
        for m in result["methods"]:
            cells = []
            for s in scenarios:
                r = next(r for r in result["paper_table2"]
                         if r["config"] == config and r["scenario"] == s and r["method"] == m)
                cells += [f"{r['recognition_rate']}", f"{r['grasp_success']}"]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
