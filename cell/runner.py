"""One run of the cell: connect, cycle (Alg. 1), record cycles.jsonl / PNGs / report.json."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cell.config import SystemConfig
from cell.controller import CellController, CycleRecord
from cell.report import RunRecorder, top_view_png
from cell.wiring import Devices, build_detector
from hal.errors import DeviceError


@dataclass(frozen=True)
class RunOptions:
    sim: bool
    scenario: int
    seed: int
    max_cycles: int
    speed_factor: float


def cycle_line(rec: CycleRecord) -> str:
    best = max(rec.scores) if rec.scores else float("nan")
    return (f"[cycle {rec.cycle:3d}] {rec.n_instances} instance(s), best SC {best:.2f} -> "
            f"{rec.outcome or '-'}{(': ' + rec.reason) if rec.reason else ''} | perception "
            f"{rec.perception_ms:.0f} ms, planning {rec.planning_ms:.0f} ms, wall {rec.wall_s:.2f} s"
            + (f", sim {rec.sim_s:.1f} s" if rec.sim_s is not None else ""))


def run_cell(cfg: SystemConfig, devices: Devices, opts: RunOptions, out: Path,
             echo: Callable[[str], None] = lambda line: None,
             on_cycle: Callable[[CycleRecord, CellController], None] | None = None) -> dict:
    """Run until done / fault / e-stop / max_cycles and return the report (also written
    to out/report.json). `on_cycle` lets a caller watch (or disturb) each finished cycle."""
    s = cfg.system
    sim = devices.sim
    objects_total = len(sim.world.objects) if sim is not None else None
    recorder = RunRecorder(out)
    ws = devices.safety.workspace

    def record(rec: CycleRecord, ctl: CellController) -> None:
        recorder.write_cycle(rec.as_json())
        if ctl.cloud is not None:
            top_view_png(out / f"cycle_{rec.cycle:03d}.png", ctl.cloud.p_base, ctl.instances,
                         rec.chosen, ctl.grasp if rec.chosen is not None else None, ws.min_m,
                         ws.max_m, f"{s.name} | cycle {rec.cycle} | {rec.outcome}")
        echo(cycle_line(rec))
        if on_cycle is not None:
            on_cycle(rec, ctl)

    echo(f"cell: {s.name} with " + (f"simulated twins, scenario {opts.scenario}, seed {opts.seed}, "
                                    f"{objects_total} objects, speed x{opts.speed_factor:g}"
                                    if sim is not None else "hardware drivers"))
    controller = CellController(cfg, devices, build_detector(cfg), on_cycle=record)
    t0 = time.perf_counter()
    try:
        devices.connect()
        end_state = controller.run(opts.max_cycles)
    except DeviceError as exc:  # connect failed: nothing has moved
        controller.fault_reason = f"{type(exc).__name__}: {exc}"
        end_state = "fault"
    except KeyboardInterrupt:
        devices.arm.stop()
        end_state = "interrupted"
    finally:
        devices.close()
        recorder.close()
    records = controller.records
    report = {
        "system": s.name,
        "config": str(cfg.path),
        "sim": sim is not None,
        "scenario": opts.scenario if sim is not None else None,
        "seed": opts.seed if sim is not None else None,
        "objects_total": objects_total,
        "objects_picked": controller.objects_picked,
        "attempts": controller.attempts,
        "grasp_success_rate": (round(controller.objects_picked / controller.attempts, 4)
                               if controller.attempts else None),
        "cycles": len(records),
        "end_state": end_state,
        "end_reason": controller.fault_reason or controller.end_reason,
        "given_up_spots": [[round(float(v), 4) for v in sp.xy_m] for sp in controller.given_up_spots()],
        "wall_s": round(time.perf_counter() - t0, 3),
        "sim_s": round(sim.sim_time_s, 3) if sim is not None else None,
        "perception_ms": [r.perception_ms for r in records],
        "planning_ms": [r.planning_ms for r in records],
    }
    path = recorder.write_report(report)
    echo(f"cell: {end_state}: picked {report['objects_picked']}"
         + (f"/{objects_total}" if objects_total is not None else "")
         + f" in {report['attempts']} attempt(s), wall {report['wall_s']:.1f} s"
         + (f", sim {report['sim_s']:.1f} s" if report["sim_s"] is not None else "")
         + (f" ({report['end_reason']})" if report["end_reason"] else "") + f"; report: {path}")
    return report
