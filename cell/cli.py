"""`cell` command line: validate configs, run the cell (hardware or --sim)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2


def _load(path: str):
    from cell.config import ConfigError, load_system

    try:
        return load_system(path), None
    except ConfigError as exc:
        return None, exc


def _print_problems(header: str, err) -> None:
    print(f"{header} ({len(err.problems)} problem(s))")
    for p in err.problems:
        print(f"  {p}")


def cmd_validate(args) -> int:
    cfg, err = _load(args.config)
    if err is not None:
        _print_problems(f"{args.config}: invalid", err)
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
        _print_problems(f"{args.config}: invalid, nothing started", err)
        return EXIT_CONFIG
    from cell.runner import RunOptions, run_cell
    from cell.wiring import build_devices
    from hal.errors import UnknownDriver

    s = cfg.system
    opts = RunOptions(
        sim=args.sim,
        scenario=args.scenario if args.scenario is not None else s.sim.scenario,
        seed=args.seed if args.seed is not None else s.sim.seed,
        max_cycles=args.max_cycles or s.cell.max_cycles,
        speed_factor=args.speed if args.speed is not None else s.sim.speed_factor,
    )
    out = Path(args.out or f"runs/{Path(args.config).stem}-scenario{opts.scenario}-seed{opts.seed}")
    out.mkdir(parents=True, exist_ok=True)
    _setup_logging(out)
    try:
        devices = build_devices(cfg, sim=opts.sim, scenario=opts.scenario, seed=opts.seed,
                                speed_factor=opts.speed_factor)
    except UnknownDriver as exc:
        print(f"cell: {exc}. Real drivers are not part of this build yet; add --sim to run the "
              f"simulated twins of the same models.", file=sys.stderr)
        return EXIT_CONFIG
    report = run_cell(cfg, devices, opts, out, echo=print)
    return EXIT_OK if report["end_state"] in ("done", "max_cycles") else EXIT_FAILED


def cmd_bench(args) -> int:
    for path in args.config:
        _, err = _load(path)
        if err is not None:
            print(f"{path}: invalid configuration; run `cell validate --config {path}`", file=sys.stderr)
            return EXIT_CONFIG
    from cell.bench import main_bench

    return main_bench(args)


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

    b = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = b.add_subparsers(dest="bench", required=True)
    bs = bsub.add_parser("sim", help="simulated cells over systems x scenarios x seeds")
    bs.add_argument("--config", nargs="+", default=["configs/system1.yaml", "configs/system2.yaml"])
    bs.add_argument("--scenarios", default="1-6", help="e.g. 1-6 or 1,3")
    bs.add_argument("--seeds", default="0-2", help="e.g. 0-4")
    bs.add_argument("--speed", type=float, default=float("inf"), help="speed factor (default inf)")
    bs.add_argument("--compact", action="store_true", help="one-line JSON")
    bs.set_defaults(func=cmd_bench)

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
