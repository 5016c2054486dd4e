"""`cell bench sim`: run simulated cells over systems × scenarios × seeds, print JSON."""

from __future__ import annotations

import json
import logging
import math
import tempfile
from pathlib import Path

from cell.config import load_system
from cell.runner import RunOptions, run_cell
from cell.wiring import build_devices


def parse_range(text: str) -> list[int]:
    """'1-3,5' -> [1, 2, 3, 5]."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def bench_sim(configs: list[str], scenarios: list[int], seeds: list[int], speed_factor: float) -> dict:
    logging.getLogger("cell").setLevel(logging.ERROR)
    runs = []
    for config in configs:
        cfg = load_system(config)
        for scenario in scenarios:
            for seed in seeds:
                devices = build_devices(cfg, sim=True, scenario=scenario, seed=seed, speed_factor=speed_factor)
                opts = RunOptions(True, scenario, seed, cfg.system.cell.max_cycles, speed_factor)
                with tempfile.TemporaryDirectory() as out:
                    r = run_cell(cfg, devices, opts, Path(out))
                runs.append({k: r[k] for k in ("scenario", "seed", "objects_total", "objects_picked",
                                               "attempts", "end_state", "wall_s", "sim_s")}
                            | {"config": config,
                               "perception_ms_mean": round(sum(r["perception_ms"]) / max(1, len(r["perception_ms"])), 1),
                               "planning_ms_mean": round(sum(r["planning_ms"]) / max(1, len(r["planning_ms"])), 1)})
    summary = []
    for config in configs:
        for scenario in scenarios:
            rs = [r for r in runs if r["config"] == config and r["scenario"] == scenario]
            total = sum(r["objects_total"] for r in rs)
            picked = sum(r["objects_picked"] for r in rs)
            attempts = sum(r["attempts"] for r in rs)
            summary.append({
                "config": config, "scenario": scenario, "runs": len(rs),
                "cleared_rate": round(picked / total, 4) if total else None,
                "grasp_success_rate": round(picked / attempts, 4) if attempts else None,
                "all_done": all(r["end_state"] == "done" for r in rs),
                "wall_s_max": max(r["wall_s"] for r in rs),
            })
    return {"speed_factor": None if math.isinf(speed_factor) else speed_factor,
            "summary": summary, "runs": runs}


def main_bench(args) -> int:
    result = bench_sim(args.config, parse_range(args.scenarios), parse_range(args.seeds), args.speed)
    text = json.dumps(result, indent=None if args.compact else 2)
    print(text)
    return 0
