"""`cell bench sim`: run simulated cells over systems × scenarios × seeds, print JSON.
`cell bench control`: e-stop latency through the control API (optionally with many event
streams open), print JSON."""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from cell.config import load_system, with_cell
from cell.control import ControlClient, Endpoint
from cell.fanout import map_ordered
from cell.runner import RunOptions, run_cell
from cell.wiring import build_devices
from hal.base import ArmState

ESTOP_TARGET_P50_MS = 50.0


def parse_range(text: str) -> list[int]:
    """'1-3,5' -> [1, 2, 3, 5]."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def bench_sim(configs: list[str], scenarios: list[int], seeds: list[int], speed_factor: float,
              physics: str | None = None, overlap: bool = True, workers: int = 1,
              ray_address: str | None = None) -> dict:
    """`physics` (geometric / mujoco, default each file's sim.physics): with mujoco each run
    also reports the physics engine's counters (steps, outcomes) and how many objects
    really landed in the bin. `overlap` False: capture at home only. One task per run
    (cell.fanout: `workers` processes or Ray at `ray_address`). Wall-clock figures, which
    differ from run to run, are apart in `timing` (one entry per run, same order), so
    `summary` and `runs` of a seeded sweep are the same however it ran."""
    jobs = [(config, scenario, seed) for config in configs for scenario in scenarios
            for seed in seeds]
    results = list(map_ordered(partial(_bench_run, speed_factor, physics, overlap), jobs,
                               workers, ray_address, "bench sim", "run"))
    runs = [run for run, _ in results]
    summary = []
    for config in configs:
        for scenario in scenarios:
            rs = [r for r in runs if r["config"] == config and r["scenario"] == scenario]
            total = sum(r["objects_total"] for r in rs)
            picked = sum(r["objects_picked"] for r in rs)
            placed = sum(r["objects_placed"] for r in rs)
            attempts = sum(r["attempts"] for r in rs)
            summary.append({
                "config": config, "scenario": scenario, "runs": len(rs),
                "cleared_rate": round(picked / total, 4) if total else None,
                "grasp_success_rate": round(picked / attempts, 4) if attempts else None,
                "placed_rate": round(placed / total, 4) if total else None,  # really in the bin
                "all_done": all(r["end_state"] == "done" for r in rs),
            })
    return {"speed_factor": None if math.isinf(speed_factor) else speed_factor,
            "physics": physics, "summary": summary, "runs": runs,
            "timing": [timing for _, timing in results]}


def _bench_run(speed_factor: float, physics: str | None, overlap: bool,
               job: tuple[str, int, int]) -> tuple[dict, dict]:
    """One simulated cell of `bench_sim`: its row and its wall-clock timing."""
    config, scenario, seed = job
    logging.getLogger("cell").setLevel(logging.ERROR)
    cfg = with_cell(load_system(config), overlap_capture=overlap)
    devices = build_devices(cfg, sim=True, scenario=scenario, seed=seed,
                            speed_factor=speed_factor, physics=physics)
    opts = RunOptions(True, scenario, seed, cfg.system.cell.max_cycles, speed_factor)
    with tempfile.TemporaryDirectory() as out:
        r = run_cell(cfg, devices, opts, Path(out))
        cycles = [json.loads(line) for line in
                  (Path(out) / "cycles.jsonl").read_text().splitlines() if line]
    devices.sim.come_to_rest()
    run = ({k: r[k] for k in ("scenario", "seed", "objects_total", "objects_picked",
                              "attempts", "end_state", "sim_s")}
           | {"config": config, "physics": physics or cfg.system.sim.physics,
              "objects_placed": devices.sim.objects_placed,
              # why attempts failed (the gripper twin's or physics' reason)
              "failures": [f"{c['outcome']}: {c.get('reason', '')}" for c in cycles
                           if c.get("outcome") in ("missed", "slipped")]})
    timing = {"config": config, "scenario": scenario, "seed": seed, "wall_s": r["wall_s"],
              "perception_ms_mean": round(sum(r["perception_ms"]) / max(1, len(r["perception_ms"])), 1),
              "planning_ms_mean": round(sum(r["planning_ms"]) / max(1, len(r["planning_ms"])), 1)}
    if devices.sim.physics is not None:
        counters = devices.sim.physics.counters()
        run["physics_counters"] = {k: v for k, v in counters.items() if "wall" not in k}
        timing["physics_wall"] = {k: v for k, v in counters.items() if "wall" in k}
    return run, timing


def main_bench(args) -> int:
    result = bench_sim(args.config, parse_range(args.scenarios), parse_range(args.seeds), args.speed,
                       physics=getattr(args, "physics", None), overlap=not args.no_overlap,
                       workers=args.workers, ray_address=args.ray)
    text = json.dumps(result, indent=None if args.compact else 2)
    print(text)
    return 0


def wait_until(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


class EventStreams:
    """`n` GET /api/events streams held open and drained by another process, as n operator
    screens on other machines would hold them (an in-process reader would compete with the
    server for the interpreter lock)."""

    def __init__(self, address: str, n: int) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "cell.bench", "hold-streams", address, str(n)],
            stdout=subprocess.PIPE, text=True)
        line = self._proc.stdout.readline()
        self.accepted = int(line) if line.strip().isdigit() else 0

    def close(self) -> None:
        self._proc.terminate()
        self._proc.wait(10)


def hold_streams(address: str, n: int) -> None:
    """The stream holder's process: open the streams, print how many the server accepted,
    then read and drop whatever comes until terminated."""
    host, _, port = address.rpartition(":")
    sel = selectors.DefaultSelector()
    socks = []
    for _ in range(n):
        sock = socket.create_connection((host, int(port)), timeout=5.0)
        sock.sendall(f"GET /api/events HTTP/1.1\r\nHost: {address}\r\n\r\n".encode())
        socks.append(sock)
    accepted = 0
    for sock in socks:
        accepted += sock.recv(4096).startswith(b"HTTP/1.1 200")
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ)
    print(accepted, flush=True)
    while True:
        for key, _ in sel.select(1.0):
            try:
                if not key.fileobj.recv(65536):
                    sel.unregister(key.fileobj)
            except OSError:
                sel.unregister(key.fileobj)


def bench_control(config: str, trials: int, speed_factor: float, streams: int = 0) -> dict:
    """A simulated cell (scenario 1) serving its control API on a free loopback port; each
    trial: `start`, wait until the arm twin moves, POST /api/estop, then time until the twin
    reports ESTOP with every joint velocity zero; `reset` (homes) before the next. With
    `streams`, that many event streams stay open meanwhile."""
    logging.getLogger("cell").setLevel(logging.ERROR)
    cfg = load_system(config)
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=speed_factor)
    arm = devices.arm
    up: dict = {}
    started = threading.Event()

    def on_started(ctl, server) -> None:
        up["ctl"], up["address"] = ctl, f"127.0.0.1:{server.port}"
        started.set()

    def moving() -> bool:
        st = arm.get_status()
        return st.state is ArmState.MOVING and bool(np.any(st.joint_velocity_rad_s != 0))

    def at_rest() -> bool:
        st = arm.get_status()
        return st.state is ArmState.ESTOP and not np.any(st.joint_velocity_rad_s)

    latencies, requests, problems = [], [], []
    opts = RunOptions(True, 1, 0, cfg.system.cell.max_cycles, speed_factor)
    with tempfile.TemporaryDirectory() as out:
        def cell() -> None:
            try:
                run_cell(cfg, devices, opts, Path(out), control=Endpoint("127.0.0.1", 0),
                         wait=True, on_started=on_started)
            except Exception as exc:  # reported by the waiting thread
                up["error"] = exc

        runner = threading.Thread(target=cell, name="bench-cell", daemon=True)
        runner.start()
        if not wait_until(lambda: started.is_set() or not runner.is_alive(), 120):
            raise RuntimeError("the simulated cell did not start within 120 s")
        if "error" in up:
            raise up["error"]
        held = EventStreams(up["address"], streams) if streams else None
        try:
            with ControlClient(up["address"]) as client:
                for trial in range(trials):
                    if not wait_until(lambda: client.status()["state"] == "idle", 120, 0.02):
                        problems.append(f"trial {trial}: the cell did not return to idle")
                        break
                    client.command("start")
                    if not wait_until(moving, 120, 0.0005):
                        problems.append(f"trial {trial}: the arm never moved ({client.status()['state']})")
                        break
                    t0 = time.perf_counter()
                    client.command("estop")
                    t_reply = time.perf_counter()
                    if not wait_until(at_rest, 5.0, 0.0002):
                        problems.append(f"trial {trial}: the arm twin did not come to rest")
                        break
                    latencies.append((time.perf_counter() - t0) * 1e3)
                    requests.append((t_reply - t0) * 1e3)
                    client.command("reset")
        finally:
            if held is not None:
                held.close()
            up["ctl"].request_exit()
            runner.join(60)
    p50 = _percentile(latencies, 50)
    return {"config": config, "speed_factor": speed_factor, "trials": len(latencies),
            "event_streams": {"asked": streams, "served": held.accepted if held else 0},
            "estop_to_rest_ms": {"p50": p50, "p95": _percentile(latencies, 95),
                                 "max": round(max(latencies), 2) if latencies else None},
            "estop_request_ms": {"p50": _percentile(requests, 50), "p95": _percentile(requests, 95)},
            "target_p50_ms": ESTOP_TARGET_P50_MS,
            "meets_target": p50 is not None and p50 <= ESTOP_TARGET_P50_MS,
            "problems": problems}


if __name__ == "__main__" and sys.argv[1:2] == ["hold-streams"]:
    hold_streams(sys.argv[2], int(sys.argv[3]))
