"""`cell` command line: validate configs, run the cell (hardware or --sim), operate a
running cell (`cell status|start|stop|pause|resume|estop|reset`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from cell import progress
from cell.config import METHODS, ConfigError
from cell.fanout import FanoutError, add_args as _fanout_args

EXIT_OK, EXIT_FAILED, EXIT_CONFIG, EXIT_REFUSED = 0, 1, 2, 3


def _load(path: str):
    from cell.config import load_system

    try:
        return load_system(path), None
    except ConfigError as exc:
        return None, exc


def _load_to_start(path: str):
    """The validated config, or None after printing every problem (nothing is started)."""
    cfg, err = _load(path)
    if err is not None:
        _print_problems(f"{path}: invalid, nothing started", err)
    return cfg


def _config_invalid(path: str) -> bool:
    """True (after saying so on stderr) when the system file at `path` does not validate."""
    _, err = _load(path)
    if err is not None:
        print(f"{path}: invalid configuration; run `cell validate --config {path}`", file=sys.stderr)
    return err is not None


def _scenario_seed(args, cfg) -> tuple[int, int]:
    """--scenario / --seed, defaulting to the system file's `sim:` section."""
    sim = cfg.system.sim
    return (args.scenario if args.scenario is not None else sim.scenario,
            args.seed if args.seed is not None else sim.seed)


def _print_problems(header: str, err, file=None) -> None:
    print(f"{header} ({len(err.problems)} problem(s))", file=file)
    for p in err.problems:
        print(f"  {p}", file=file)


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
    cfg = _load_to_start(args.config)
    if cfg is None:
        return EXIT_CONFIG
    from cell.control import ControlError, Endpoint, check_bind, parse_address, resolve_token
    from cell.runner import RunOptions, run_cell
    from cell.wiring import build_devices
    from hal.errors import UnknownDriver

    s = cfg.system
    try:
        host, port = parse_address(args.control) if args.control else (s.control.host, s.control.port)
        endpoint = Endpoint(host, port, resolve_token(s.control.token))
        check_bind(endpoint.host, endpoint.token)
    except ControlError as exc:
        print(f"cell: {exc}; nothing started", file=sys.stderr)
        return EXIT_CONFIG
    viz = _viz_target(args)
    if args.no_overlap:
        from cell.config import with_cell

        cfg = with_cell(cfg, overlap_capture=False)
    scenario, seed = _scenario_seed(args, cfg)
    opts = RunOptions(
        sim=args.sim,
        scenario=scenario,
        seed=seed,
        max_cycles=args.max_cycles or s.cell.max_cycles,
        speed_factor=args.speed if args.speed is not None else s.sim.speed_factor,
    )
    if opts.sim and s.camera.driver == "replay":
        # A recording cannot answer the twin arm's picks: the scene would never change.
        print(f"cell: --sim replaces the camera's `driver: replay` ({s.camera.options.get('path')}) "
              f"by the {cfg.camera.model} twin; for perception on the recording run `cell detect "
              f"--config {args.config} --frames {s.camera.options.get('path')} --out DIR`",
              file=sys.stderr)
    out = Path(args.out or f"runs/{Path(args.config).stem}-scenario{opts.scenario}-seed{opts.seed}")
    out.mkdir(parents=True, exist_ok=True)
    _setup_logging(out)
    try:
        devices = build_devices(cfg, sim=opts.sim, scenario=opts.scenario, seed=opts.seed,
                                speed_factor=opts.speed_factor, physics=args.physics)
    except (UnknownDriver, ValueError) as exc:
        print(f"cell: {exc}. Add --sim to run the simulated twins of the same models.",
              file=sys.stderr)
        return EXIT_CONFIG
    if args.record:
        from cell.record import depth_unit_for
        from hal.cameras.recording import RecordingCamera

        devices.camera = RecordingCamera(devices.camera, args.record,
                                         depth_unit_m=depth_unit_for(cfg.camera.depth_range_m[1]),
                                         camera_model=cfg.camera.model)
    from cell.viz import observe

    try:
        with observe(viz, out.name) as hooks:
            report = run_cell(cfg, devices, opts, out, echo=lambda line: print(line, flush=True),
                              control=endpoint, wait=args.wait, handle_signals=True, **hooks)
    except ControlError as exc:
        print(f"cell: {exc}; nothing started (another `cell run` there? pick another port "
              f"with --control HOST:PORT)", file=sys.stderr)
        return EXIT_FAILED
    if args.record:
        print(f"cell: recorded {devices.camera.n_frames} frame(s) to {args.record} "
              f"(play back with `driver: replay`, options: {{path: {args.record}}})")
    return EXIT_OK if report["end_state"] in ("done", "max_cycles", "stopped") else EXIT_FAILED


def _client(args):
    """The control client for --connect / --config / --token (None: message printed)."""
    from cell.control import (DEFAULT_ADDRESS, ControlClient, ControlError, Endpoint,
                              resolve_token)

    address, configured_token = args.connect, None
    if args.config:
        cfg, err = _load(args.config)
        if err is not None:
            _print_problems(f"{args.config}: invalid", err)
            return None
        c = cfg.system.control
        configured_token = c.token
        # a server bound to every address is reached on loopback
        host = "127.0.0.1" if c.host in ("0.0.0.0", "::", "") else c.host
        address = address or Endpoint(host, c.port).address
    try:
        return ControlClient(address or DEFAULT_ADDRESS, args.token or resolve_token(configured_token),
                             timeout_s=args.timeout)
    except ControlError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return None


def _status_line(st: dict) -> str:
    rate = st.get("success_rate")
    line = (f"state {st['state']}" + (f" (from {st['paused_from']})" if st.get("paused_from") else "")
            + f", cycle {st['cycle']}, picked {st['objects_picked']} in {st['attempts']} attempt(s)"
            + (f", success {rate:.0%}" if rate is not None else ""))
    if st.get("pending"):
        line += f", pending: {', '.join(st['pending'])}"
    if st.get("end_reason"):
        line += f" ({st['end_reason']})"
    return line


def cmd_operate(args) -> int:
    from cell.control import Refused, Unreachable

    client = _client(args)
    if client is None:
        return EXIT_CONFIG
    with client:
        try:
            st = client.status() if args.command == "status" else client.command(args.command)
        except Unreachable as exc:
            print(f"cell {args.command}: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except Refused as exc:
            print(f"cell {args.command}: {exc}", file=sys.stderr)
            return EXIT_REFUSED if exc.status_code == 409 else EXIT_FAILED
    if args.command == "status":
        print(json.dumps(st) if args.json else _status_line(st))
    else:
        print(f"cell {args.command}: accepted; {_status_line(st)}")
    return EXIT_OK


def cmd_emulate(args) -> int:
    cfg = _load_to_start(args.config)
    if cfg is None:
        return EXIT_CONFIG
    import signal
    import threading

    from cell.emulate import EmulateError, serve, start_emulators

    try:
        scenario, seed = _scenario_seed(args, cfg)
        cell = start_emulators(cfg, scenario=scenario, seed=seed,
                               speed_factor=args.speed or cfg.system.sim.speed_factor,
                               vendor_ports=not args.ephemeral_ports,
                               replay=Path(args.replay) if args.replay else None)
    except EmulateError as exc:
        print(f"cell emulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except OSError as exc:  # a vendor port already taken, most often
        print(f"cell emulate: cannot start: {exc} (another emulator running? try "
              f"--ephemeral-ports)", file=sys.stderr)
        return EXIT_FAILED
    for line in cell.describe():
        print(f"emulate: {line}")
    if args.write_config:
        try:
            print(f"emulate: wrote {cell.write_config(Path(args.write_config))}; run "
                  f"`cell run --config {args.write_config}`")
        except EmulateError as exc:
            cell.stop()
            print(f"cell emulate: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sys.stdout.flush()
    serve(cell, stop, echo=lambda line: print(line, flush=True))
    return EXIT_OK


def cmd_record(args) -> int:
    cfg = _load_to_start(args.config)
    if cfg is None:
        return EXIT_CONFIG
    from cell.record import record_frames
    from hal.errors import DeviceError

    try:
        scenario, seed = _scenario_seed(args, cfg)
        summary = record_frames(cfg, sim=args.sim, frames=args.frames, out=Path(args.out),
                                scenario=scenario, seed=seed)
    except (DeviceError, ValueError) as exc:
        print(f"cell record: {exc}", file=sys.stderr)
        return EXIT_FAILED
    print(json.dumps(summary))
    return EXIT_OK


def cmd_detect(args) -> int:
    cfg = _load_to_start(args.config)
    if cfg is None:
        return EXIT_CONFIG
    overrides = _overrides(args.set)
    if overrides is None:
        return EXIT_CONFIG
    from cell.detect import parse_index, run_detect
    from cell.evaluate import perception_params
    from hal.errors import DeviceError, UnknownDriver
    from perception.errors import PerceptionError

    try:
        parse_index(args.index)
        params = perception_params(cfg, overrides)
    except ValueError as exc:
        print(f"cell detect: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        failed = run_detect(cfg, args, params, echo=lambda line: print(line, flush=True),
                            viz=_viz_target(args))
    except (DeviceError, UnknownDriver, PerceptionError, ValueError) as exc:
        print(f"cell detect: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if failed:
        print(f"cell detect: perception refused {failed} frame(s) (their rows in "
              f"{Path(args.out) / 'detections.jsonl'} say why)", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def cmd_bench(args) -> int:
    if any(_config_invalid(path) for path in args.config):
        return EXIT_CONFIG
    from cell.bench import main_bench

    return main_bench(args)


def cmd_bench_control(args) -> int:
    if _config_invalid(args.config):
        return EXIT_CONFIG
    from cell.bench import bench_control

    result = bench_control(args.config, args.trials, args.speed, streams=args.streams)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return EXIT_OK if result["trials"] == args.trials else EXIT_FAILED


def cmd_bench_estop_race(args) -> int:
    from cell.estop_race import bench_estop_race

    result = bench_estop_race(args.arm, args.trials, args.seed)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return EXIT_OK if result["bad_outcomes"] == 0 else EXIT_FAILED


def cmd_bench_fuzz(args) -> int:
    import tempfile

    from cell.fuzz import fuzz
    from cell.fuzz_targets import build_targets, select_targets

    with tempfile.TemporaryDirectory(prefix="cdrgp-fuzz-") as tmp:
        targets = build_targets(Path(tmp))
        try:
            targets = select_targets(targets, args.target) if args.target else targets
        except ValueError as exc:
            print(f"cell bench fuzz: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        result = fuzz(targets, args.inputs, args.seed, args.workers,
                      artifacts=Path(args.artifacts) if args.artifacts else None)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return EXIT_OK if result["findings"] == 0 else EXIT_FAILED


def cmd_bench_soak(args) -> int:
    if _config_invalid(args.config):
        return EXIT_CONFIG
    from cell.soak import bench_soak

    result = bench_soak(args.config, args.cycles, args.seed, args.fault_prob)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return EXIT_OK if result["findings"] == 0 else EXIT_FAILED


def _system_for(camera: str) -> Path | None:
    from cell.evaluate import system_of_camera

    try:
        return system_of_camera(camera)
    except ValueError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return None


def _kind(text: str):
    return text if text in ("boxes", "open") else int(text)


def cmd_dataset_generate(args) -> int:
    from functools import partial

    from cell.config import ConfigError
    from cell.fanout import map_ordered
    from cell.wiring import capture_rig_of_system
    from simulators.dataset import generate_dataset

    system = _system_for(args.camera)
    if system is None:
        return EXIT_CONFIG
    scenes = partial(map_ordered, workers=args.workers, ray_address=args.ray, desc="dataset",
                     unit="scene")
    try:
        out = generate_dataset(capture_rig_of_system(system), str(system), _kind(args.kind),
                               args.scenes, args.seed, args.out, camera_pose_jitter=args.jitter,
                               realism=args.realism, map_scenes=scenes)
    except (ConfigError, ValueError, FileExistsError) as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"dataset: {args.scenes} scenes of {args.kind} from {system} written to {out}")
    return EXIT_OK


def cmd_train(args) -> int:
    from perception.nn.train import train

    report = train(args.config, args.resume,
                   progress_bar=progress.bar if progress.enabled() else None)
    print(json.dumps(report, indent=2, default=str))
    return EXIT_OK


def cmd_eval_segmentation(args) -> int:
    from cell.evaluate import TEST_SEED, eval_segmentation
    from perception.errors import InvalidCheckpoint

    system = _system_for(args.camera)
    if system is None:
        return EXIT_CONFIG
    overrides = _overrides(args.set)
    if overrides is None:
        return EXIT_CONFIG
    try:
        result = eval_segmentation(system, args.method, _kind(args.scenario), args.scenes,
                                   TEST_SEED if args.seed is None else args.seed, args.checkpoint,
                                   overrides, args.realism, args.workers, args.ray,
                                   _viz_target(args))
    except (ValueError, InvalidCheckpoint) as exc:  # a checkpoint that does not fit the method
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return EXIT_OK


def cmd_eval_grasping(args) -> int:
    if _load_to_start(args.config) is None:
        return EXIT_CONFIG
    from cell.eval_grasping import eval_grasping

    result = eval_grasping(args.config, args.scenario, args.episodes, args.seed, args.physics,
                           args.method, overlap=not args.no_overlap, viz=_viz_target(args),
                           workers=args.workers, ray_address=args.ray)
    print(json.dumps(result) if args.json else json.dumps(result, indent=1))
    return EXIT_OK


def cmd_eval_table2(args) -> int:
    from cell.eval_grasping import TABLE2_SYSTEMS, eval_table2, table2_text

    for config in TABLE2_SYSTEMS:
        if _load_to_start(config) is None:
            return EXIT_CONFIG
    result = eval_table2(args.episodes, args.seed, args.physics, args.method,
                         full=not args.paper_only, viz=_viz_target(args),
                         workers=args.workers, ray_address=args.ray)
    print(json.dumps(result) if args.json else table2_text(result))
    return EXIT_OK


def cmd_eval_table(args) -> int:
    from cell.evaluate import TEST_SEED, eval_table
    from perception.errors import InvalidCheckpoint

    for camera in args.camera:
        if _system_for(camera) is None:
            return EXIT_CONFIG
    from cell.bench import parse_range

    scenarios = ["boxes"] if args.scenarios == "boxes" else parse_range(args.scenarios)
    overrides = _overrides(args.set)
    if overrides is None:
        return EXIT_CONFIG
    try:
        rows = eval_table(args.camera, scenarios, args.method, args.scenes,
                          TEST_SEED if args.seed is None else args.seed, args.checkpoint, overrides,
                          args.realism, args.workers, args.ray, _viz_target(args))
    except (ValueError, InvalidCheckpoint) as exc:  # a checkpoint that does not fit the method
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(json.dumps(rows, indent=None if args.json else 1))
    return EXIT_OK


def cmd_bench_perception(args) -> int:
    from cell.evaluate import bench_perception

    system = _system_for(args.camera)
    if system is None:
        return EXIT_CONFIG
    if args.recording_config and _config_invalid(args.recording_config):
        return EXIT_CONFIG
    from hal.errors import DeviceError

    try:
        result = bench_perception(system, args.method, args.frames, checkpoint=args.checkpoint,
                                  recording=Path(args.recording) if args.recording else None,
                                  recording_cfg=args.recording_config)
    except (DeviceError, ValueError) as exc:
        print(f"cell bench perception: {exc}", file=sys.stderr)
        return EXIT_FAILED
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return EXIT_OK


def cmd_scenarios(args) -> int:
    from simulators.scenarios import SCENARIOS

    for n, text in SCENARIOS.items():
        print(f"{n}: {text}")
    return EXIT_OK


def _overrides(pairs: list[str]) -> dict[str, str] | None:
    """`--set NAME=VALUE` pairs as a dict; None (after saying why) when one has no '='."""
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            print(f"cell: --set needs NAME=VALUE (a perception parameter), got {pair!r}",
                  file=sys.stderr)
            return None
        out[name.strip()] = value.strip()
    return out


def _set_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a perception parameter for this evaluation (repeatable), "
                        "e.g. contact_colour_tol=0")


def _viz_args(p: argparse.ArgumentParser) -> None:
    """--viz / --viz-connect / --viz-save: a Rerun recording (cell/viz.py, the viz extra)."""
    p.add_argument("--viz", action="store_true", help="log to a Rerun viewer spawned here")
    p.add_argument("--viz-connect", metavar="URL", help="log to a running Rerun viewer, e.g. "
                   "rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--viz-save", metavar="FILE.rrd", help="write a Rerun recording (evaluations: "
                   "one file per episode or scene, FILE-<name>.rrd)")


def _viz_target(args):
    """The recording target the --viz flags name (None: none given). Without rerun-sdk it
    says so and exits 2, like a bad argument, before anything starts."""
    from cell.viz import VizTarget, VizUnavailable

    try:
        return VizTarget.from_args(args)
    except VizUnavailable as exc:
        print(f"cell: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None


def _realism_arg(p: argparse.ArgumentParser, default: str) -> None:
    """--realism on|off|LIST: the twins' realism knob (simulators/realism.py); `cell eval`
    defaults to on (the scenes a real cell meets), dataset generation to off."""

    def realism(text: str):
        from simulators.realism import Realism

        try:
            return Realism.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    p.add_argument("--realism", type=realism, default=default, metavar="on|off|LIST",
                   help=f"harder twin scenes and frames (default {default}; README: Realistic twins): on, off, or "
                        "a comma list of print, one_colour, table, background, sensor, library "
                        "(library: objects of the held-out split; dataset generate: the train split)")


def _detector_args(p: argparse.ArgumentParser) -> None:
    """--camera / --method / --checkpoint: which system's camera and which detector."""
    p.add_argument("--camera", required=True, help="camera model (or a system yaml)")
    p.add_argument("--method", choices=METHODS, help="detector (default: the system's)")
    p.add_argument("--checkpoint", help="network weights (default: the system's)")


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
    r.add_argument("--no-overlap", action="store_true", help="capture at home only, not while "
                   "the arm carries an object to the bin (cell.overlap_capture)")
    r.add_argument("--physics", choices=("geometric", "mujoco"),
                   help="with --sim: grasp outcomes from the gripper twin's geometric rules or "
                        "from MuJoCo contact physics (default: the system file's sim.physics)")
    r.add_argument("--out", help="output folder (default runs/<config>-scenario<N>-seed<S>)")
    r.add_argument("--record", metavar="DIR", help="also record every captured frame to DIR "
                   "(cdrgp-frames-v1; replay it with `driver: replay`)")
    r.add_argument("--wait", action="store_true", help="start idle, wait for `cell start`, keep "
                   "serving between runs until Ctrl-C / SIGTERM")
    r.add_argument("--control", metavar="HOST:PORT", help="serve the operator screen and API "
                   "here (default: the system file's control: section; port 0: any free port)")
    _viz_args(r)
    r.set_defaults(func=cmd_run)

    for name, text in (("status", "print a running cell's state (cell run serves it)"),
                       ("start", "leave idle (or done) and begin cycling"),
                       ("stop", "finish the current cycle to a safe state, then idle"),
                       ("pause", "hold at the next safe point between motion steps"),
                       ("resume", "continue from where the cell paused"),
                       ("estop", "stop arm motion at once; nothing moves until reset"),
                       ("reset", "clear a fault / e-stop once the arm reports healthy, then home")):
        op = sub.add_parser(name, help=text)
        op.add_argument("--connect", metavar="HOST:PORT", help="the cell's control API (default: "
                        "the --config file's control: section, else 127.0.0.1:8765)")
        op.add_argument("--config", help="system file whose control: section names the address")
        op.add_argument("--token", help="API token (default: $CDRGP_CONTROL_TOKEN, then the "
                        "config's control.token)")
        op.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the reply")
        if name == "status":
            op.add_argument("--json", action="store_true", help="one JSON object")
        op.set_defaults(func=cmd_operate)

    em = sub.add_parser("emulate", help="serve the system's device emulators on loopback")
    em.add_argument("--config", required=True)
    em.add_argument("--scenario", type=int, choices=range(1, 7), help="simulated scenario (1-6)")
    em.add_argument("--seed", type=int, help="scenario seed")
    em.add_argument("--speed", type=float, help="simulated seconds per wall second")
    em.add_argument("--ephemeral-ports", action="store_true",
                    help="free ports instead of the vendors' (8055/8056, 29999/30004)")
    em.add_argument("--replay", metavar="RECORDING", help="camera: replay this recording "
                    "(needed for a RealSense, which has no network protocol)")
    em.add_argument("--write-config", metavar="OUT.yaml",
                    help="write the system file with its drivers pointed at the emulators")
    em.set_defaults(func=cmd_emulate)

    rc = sub.add_parser("record", help="record frames from the configured camera (or its twin)")
    rc.add_argument("--config", required=True)
    rc.add_argument("--sim", action="store_true", help="record the camera twin")
    rc.add_argument("--frames", type=int, default=10)
    rc.add_argument("--out", required=True, help="a folder (cdrgp-frames-v1) or a .db3 file")
    rc.add_argument("--scenario", type=int, choices=range(1, 7), help="simulated scenario (1-6)")
    rc.add_argument("--seed", type=int, help="scenario seed")
    rc.set_defaults(func=cmd_record)

    dt = sub.add_parser("detect", help="perception and grasp choice on recorded frames (no arm "
                        "or gripper): label images, overlays, top views, a JSON line per frame")
    dt.add_argument("--config", required=True, help="system file: camera pose, pick area, "
                    "perception, gripper")
    dt.add_argument("--frames", required=True, metavar="DIR|X.db3",
                    help="a cdrgp-frames-v1 folder (cell record, or hand-made) or a RealSense .db3")
    dt.add_argument("--index", metavar="I|I-J", help="only frame I, or frames I to J (from 0)")
    dt.add_argument("--method", choices=METHODS, help="detector (default: the system's)")
    dt.add_argument("--checkpoint", help="network weights (default: the system's)")
    _set_arg(dt)
    dt.add_argument("--out", required=True, help="output folder")
    dt.add_argument("--json", action="store_true", help="print each frame's JSON row")
    _viz_args(dt)
    dt.set_defaults(func=cmd_detect)

    b = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = b.add_subparsers(dest="bench", required=True)
    bs = bsub.add_parser("sim", help="simulated cells over systems x scenarios x seeds")
    bs.add_argument("--config", nargs="+", default=["configs/system1.yaml", "configs/system2.yaml"])
    bs.add_argument("--scenarios", default="1-6", help="e.g. 1-6 or 1,3")
    bs.add_argument("--seeds", default="0-2", help="e.g. 0-4")
    bs.add_argument("--speed", type=float, default=float("inf"), help="speed factor (default inf)")
    bs.add_argument("--no-overlap", action="store_true", help="capture at home only")
    bs.add_argument("--physics", choices=("geometric", "mujoco"),
                    help="grasp outcomes: geometric rules or MuJoCo (default: each file's sim.physics)")
    bs.add_argument("--compact", action="store_true", help="one-line JSON")
    _fanout_args(bs)
    bs.set_defaults(func=cmd_bench)
    bp = bsub.add_parser("perception", help="per-stage perception timings (p50/p95 ms)")
    _detector_args(bp)
    bp.add_argument("--frames", type=int, default=12, help="twin frames (and at most this many "
                    "of --recording)")
    bp.add_argument("--recording", metavar="DIR|X.db3", help="also time these recorded frames "
                    "(e.g. real-size ones) in the same run, and their ratio to the twin frames")
    bp.add_argument("--recording-config", metavar="F", help="system file posing the recording "
                    "(default: the --camera system; `cell calibrate-table` writes one)")
    bp.add_argument("--json", action="store_true", help="one-line JSON")
    bp.set_defaults(func=cmd_bench_perception)
    bc = bsub.add_parser("control", help="latency from an `estop` request to the arm twin at rest "
                         "(p50/p95 ms)")
    bc.add_argument("--config", default="configs/system2.yaml")
    bc.add_argument("--trials", type=int, default=10)
    bc.add_argument("--speed", type=float, default=5.0, help="speed factor of the simulated cell")
    bc.add_argument("--json", action="store_true", help="one-line JSON")
    bc.add_argument("--streams", type=int, default=0,
                    help="open this many /api/events streams during the trials")
    bc.set_defaults(func=cmd_bench_control)
    br = bsub.add_parser("estop-race", help="random operator-command interleavings: does an "
                         "e-stop always win? (bad outcomes, JSON)")
    br.add_argument("--arm", choices=("twin", "dobot", "elite"), default="twin",
                    help="the twin, or the real driver against its protocol emulator")
    br.add_argument("--trials", type=int, default=500)
    br.add_argument("--seed", type=int, default=0)
    br.add_argument("--json", action="store_true", help="one-line JSON")
    br.set_defaults(func=cmd_bench_estop_race)
    bf = bsub.add_parser("fuzz", help="contract fuzzing of every wire parser and the config "
                         "loader (findings per target, JSON)")
    bf.add_argument("--inputs", type=int, default=100_000, help="inputs per target")
    bf.add_argument("--seed", type=int, default=0)
    bf.add_argument("--target", nargs="+", metavar="NAME",
                    help="only these targets (a prefix like `dobot` selects dobot.*)")
    bf.add_argument("--workers", type=int, help="worker processes (default: one per core; 0: "
                    "in this process, without the hang and crash watch)")
    bf.add_argument("--artifacts", metavar="DIR", help="write each example's whole input here")
    bf.add_argument("--json", action="store_true", help="one-line JSON")
    bf.set_defaults(func=cmd_bench_fuzz)
    bk = bsub.add_parser("soak", help="a simulated cell for many cycles with random injected "
                         "faults: recovery, memory, deadlock (JSON)")
    bk.add_argument("--config", default="configs/system2.yaml")
    bk.add_argument("--cycles", type=int, default=1000)
    bk.add_argument("--seed", type=int, default=0)
    bk.add_argument("--fault-prob", type=float, default=0.15,
                    help="chance of an injected fault during each cycle")
    bk.add_argument("--json", action="store_true", help="one-line JSON")
    bk.set_defaults(func=cmd_bench_soak)

    d = sub.add_parser("dataset", help="synthetic datasets from the camera twins")
    dsub = d.add_subparsers(dest="dataset", required=True)
    dg = dsub.add_parser("generate", help="write a cdrgp-boxes-v1 set (docs/PERCEPTION_CONTRACTS.md)")
    dg.add_argument("--camera", required=True, help="camera model (or a system yaml)")
    dg.add_argument("--scenes", type=int, required=True)
    dg.add_argument("--seed", type=int, required=True, help="scene i uses world seed SEED + i")
    dg.add_argument("--out", required=True)
    dg.add_argument("--kind", default="boxes", help="boxes (training blocks), a scenario 1-6, or "
                    "open (each scene's scenario drawn from its seed; needs --realism on)")
    dg.add_argument("--jitter", action="store_true", help="jitter the camera pose per scene")
    _fanout_args(dg)
    _realism_arg(dg, "off")
    dg.set_defaults(func=cmd_dataset_generate)

    t = sub.add_parser("train", help="train the policy network (configs/perception/boxes.yaml)")
    t.add_argument("--config", required=True)
    t.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluations that print figures")
    esub = e.add_subparsers(dest="eval", required=True)
    es = esub.add_parser("segmentation", help="class-agnostic AP/AP50/AP25 (ScanNet protocol)")
    _detector_args(es)
    es.add_argument("--scenario", default="1", help="1-6, or boxes")
    es.add_argument("--scenes", type=int, default=50)
    es.add_argument("--seed", type=int, help="first world seed (default 200000: never trained on)")
    es.add_argument("--json", action="store_true", help="one JSON object")
    _fanout_args(es)
    _set_arg(es)
    _realism_arg(es, "on")
    _viz_args(es)
    es.set_defaults(func=cmd_eval_segmentation)
    et = esub.add_parser("table", help="methods x cameras x scenarios on shared scenes (JSON rows)")
    et.add_argument("--method", nargs="+", choices=METHODS, default=list(METHODS))
    et.add_argument("--camera", nargs="+", default=["ainstec_pro_l_200", "realsense_d455"])
    et.add_argument("--scenarios", default="1-6", help="e.g. 1-6, 2,5,6 or boxes")
    et.add_argument("--scenes", type=int, default=20)
    et.add_argument("--seed", type=int, help="first world seed (default 200000)")
    et.add_argument("--checkpoint", help="network weights (default: the systems')")
    et.add_argument("--json", action="store_true", help="one-line JSON")
    _fanout_args(et)
    _set_arg(et)
    _realism_arg(et, "on")
    _viz_args(et)
    et.set_defaults(func=cmd_eval_table)
    eg = esub.add_parser("grasping", help="whole simulated cells per episode: recognition, grasp "
                         "success, clearance, picks per hour, failure reasons (JSON)")
    eg.add_argument("--config", required=True)
    eg.add_argument("--scenario", type=int, choices=range(1, 7), required=True)
    eg.add_argument("--episodes", type=int, default=5)
    eg.add_argument("--seed", type=int, default=0, help="first world seed (episode i: seed + i)")
    eg.add_argument("--no-overlap", action="store_true", help="capture at home only")
    eg.add_argument("--physics", choices=("geometric", "mujoco"),
                    help="grasp outcomes from (default: the system's sim.physics)")
    eg.add_argument("--method", choices=METHODS, help="detector (default: the system's)")
    eg.add_argument("--json", action="store_true", help="one-line JSON")
    _fanout_args(eg)
    _viz_args(eg)
    eg.set_defaults(func=cmd_eval_grasping)
    e2 = esub.add_parser("table2", help="the paper's Table 2 (System I scenarios 1-2, System II "
                         "3-5) and the 2 x 6 grid, methods side by side")
    e2.add_argument("--episodes", type=int, default=5)
    e2.add_argument("--seed", type=int, default=0)
    e2.add_argument("--physics", choices=("geometric", "mujoco"))
    e2.add_argument("--method", nargs="+", choices=METHODS,
                    default=["baseline", "pointgroup", "pbnet", "cdrgp"])
    e2.add_argument("--paper-only", action="store_true", help="only the paper's five cells")
    e2.add_argument("--json", action="store_true", help="JSON instead of the table")
    _fanout_args(e2)
    _viz_args(e2)
    e2.set_defaults(func=cmd_eval_table2)

    from cell.calibrate import add_calibrate_parser
    from cell.table_pose import add_parser as add_table_pose_parser

    add_calibrate_parser(sub)
    add_table_pose_parser(sub)

    sc = sub.add_parser("scenarios", help="list the simulated scenarios")
    sc.set_defaults(func=cmd_scenarios)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress.configure(json_output=getattr(args, "json", False))
    try:
        return args.func(args)
    except FanoutError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except ConfigError as exc:  # a file read after the start (a sweep's worker) went bad
        _print_problems("cell: a configuration read during the run is invalid", exc, sys.stderr)
        return EXIT_CONFIG
    except Exception as exc:  # last resort: an operator gets one clear line, the log the trace
        logging.getLogger("cell").exception("internal error")
        print(f"cell: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
