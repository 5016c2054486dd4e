"""`cell` command line: validate configs, run the cell (hardware or --sim)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2


def _load(path: str):
    from cell.config import ConfigError, load_system

    try:
        return load_system(path), None
    except ConfigError as exc:
        return None, exc


def cmd_validate(args) -> int:
    cfg, err = _load(args.config)
    if err is not None:
        print(f"{args.config}: {len(err.problems)} problem(s)")
        for p in err.problems:
            print(f"  {p}")
        return EXIT_CONFIG
    print(f"OK {args.config}: {cfg.system.name} "
          f"(robot {cfg.robot.model}/{cfg.system.robot.driver}, camera {cfg.camera.model}/"
          f"{cfg.system.camera.driver}, gripper {cfg.gripper.model}/{cfg.system.gripper.driver})")
    return EXIT_OK


def _setup_logging(out: Path) -> None:
    logger = logging.getLogger("cell")
    logger.setLevel(logging.INFO)
    logger.handlers.clear()
    fh = logging.FileHandler(out / "cell.log", mode="w", encoding="utf-8")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger.addHandler(fh)
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.WARNING)
    console.setFormatter(logging.Formatter("cell: %(levelname)s: %(message)s"))
    logger.addHandler(console)


def cmd_run(args) -> int:
    cfg, err = _load(args.config)
    if err is not None:
        print(f"{args.config}: invalid configuration ({len(err.problems)} problem(s)); run `cell validate`:")
        for p in err.problems:
            print(f"  {p}")
        return EXIT_CONFIG
    from cell.controller import CellController
    from cell.report import RunRecorder, top_view_png
    from cell.wiring import build_detector, build_devices
    from hal.errors import DeviceError, UnknownDriver

    s = cfg.system
    scenario = args.scenario if args.scenario is not None else s.sim.scenario
    seed = args.seed if args.seed is not None else s.sim.seed
    max_cycles = args.max_cycles or s.cell.max_cycles
    speed = args.speed if args.speed is not None else s.sim.speed_factor
    out = Path(args.out or f"runs/{Path(args.config).stem}-scenario{scenario}-seed{seed}")
    out.mkdir(parents=True, exist_ok=True)
    _setup_logging(out)

    try:
        devices = build_devices(cfg, sim=args.sim, scenario=scenario, seed=seed, speed_factor=speed)
    except UnknownDriver as exc:
        print(f"cell: {exc}. Real drivers are not part of this build yet; add --sim to run the "
              f"simulated twins of the same models.", file=sys.stderr)
        return EXIT_CONFIG
    detector = build_detector(cfg)
    objects_total = len(devices.sim.world.objects) if devices.sim is not None else None
    recorder = RunRecorder(out)
    ws = devices.safety.workspace

    def on_cycle(rec, ctl) -> None:
        recorder.write_cycle(rec.as_json())
        if ctl.cloud is not None:
            top_view_png(out / f"cycle_{rec.cycle:03d}.png", ctl.cloud.p_base, ctl.instances,
                         rec.chosen, ctl.grasp if rec.chosen is not None else None, ws.min_m, ws.max_m,
                         f"{s.name} | cycle {rec.cycle} | {rec.outcome}")
        best = max(rec.scores) if rec.scores else float("nan")
        print(f"[cycle {rec.cycle:3d}] {rec.n_instances} instance(s), best SC {best:.2f} -> "
              f"{rec.outcome or '-'}{(': ' + rec.reason) if rec.reason else ''} | perception "
              f"{rec.perception_ms:.0f} ms, planning {rec.planning_ms:.0f} ms, "
              f"wall {rec.wall_s:.2f} s" + (f", sim {rec.sim_s:.1f} s" if rec.sim_s is not None else ""),
              flush=True)

    mode = "simulated twins" if args.sim else "hardware drivers"
    print(f"cell: {s.name} with {mode}" + (f", scenario {scenario}, seed {seed}, "
          f"{objects_total} objects, speed x{speed:g}" if args.sim else ""), flush=True)
    controller = CellController(cfg, devices, detector, on_cycle=on_cycle)
    t0 = time.perf_counter()
    try:
        devices.connect()
        end_state = controller.run(max_cycles)
    except DeviceError as exc:
        controller.fault_reason = f"{type(exc).__name__}: {exc}"
        end_state = "fault"
    except KeyboardInterrupt:
        devices.arm.stop()
        end_state = "interrupted"
    finally:
        devices.close()
        recorder.close()
    wall_s = time.perf_counter() - t0
    records = controller.records
    report = {
        "system": s.name,
        "config": str(args.config),
        "sim": bool(args.sim),
        "scenario": scenario if args.sim else None,
        "seed": seed if args.sim else None,
        "objects_total": objects_total,
        "objects_picked": controller.objects_picked,
        "attempts": controller.attempts,
        "grasp_success_rate": round(controller.objects_picked / controller.attempts, 4) if controller.attempts else None,
        "cycles": len(records),
        "end_state": end_state,
        "end_reason": controller.fault_reason or controller.end_reason,
        "given_up_spots": [[round(float(v), 4) for v in sp.xy_m] for sp in controller.given_up_spots()],
        "wall_s": round(wall_s, 3),
        "sim_s": round(devices.sim.sim_time_s, 3) if devices.sim is not None else None,
        "perception_ms": [r.perception_ms for r in records],
        "planning_ms": [round(r.planning_ms, 2) for r in records],
    }
    path = recorder.write_report(report)
    print(f"cell: {end_state}: picked {report['objects_picked']}"
          + (f"/{objects_total}" if objects_total is not None else "")
          + f" in {report['attempts']} attempt(s), wall {report['wall_s']:.1f} s"
          + (f", sim {report['sim_s']:.1f} s" if report["sim_s"] is not None else "")
          + (f" ({report['end_reason']})" if report["end_reason"] else "") + f"; report: {path}")
    return EXIT_OK if end_state in ("done", "max_cycles") else EXIT_FAILED


def cmd_scenarios(args) -> int:
    from simulators.scenarios import SCENARIOS

    for n, text in SCENARIOS.items():
        print(f"{n}: {text}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cell", description="cdrgp robotic picking cell")
    sub = p.add_subparsers(dest="command", required=True)

    v = sub.add_parser("validate", help="check a system config and the device files it names")
    v.add_argument("--config", required=True)
    v.set_defaults(func=cmd_validate)

    r = sub.add_parser("run", help="run the cell until no object scores above C_theta")
    r.add_argument("--config", required=True)
    r.add_argument("--sim", action="store_true", help="use the simulated twin of every device")
    r.add_argument("--scenario", type=int, choices=range(1, 7), help="simulated scenario (1-6)")
    r.add_argument("--seed", type=int, help="scenario seed")
    r.add_argument("--max-cycles", type=int, help="stop after this many cycles")
    r.add_argument("--speed", type=float, help="simulated seconds per wall second (inf: no waiting)")
    r.add_argument("--out", help="output folder (default runs/<config>-scenario<N>-seed<S>)")
    r.set_defaults(func=cmd_run)

    sc = sub.add_parser("scenarios", help="list the simulated scenarios")
    sc.set_defaults(func=cmd_scenarios)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except Exception as exc:  # last resort: an operator gets one clear line, the log the trace
        logging.getLogger("cell").exception("internal error")
        print(f"cell: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
