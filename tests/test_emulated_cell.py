"""The whole cell through the wire protocols: real drivers (Elite / Dobot, AiNSTEC through
its SDK adapter, the replay camera, Modbus RTU grippers) against the emulators of
`cell emulate`, compared with the same scenario run on the in-process twins (`--sim`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cell.config import load_system
from cell.emulate import EmulateError, start_emulators
from cell.record import depth_unit_for
from cell.runner import RunOptions, run_cell
from cell.wiring import build_devices
from hal.base import ArmState
from hal.cameras.recording import RecordingCamera

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
SPEED = 50.0
# What must agree between a run through the emulators and one on the twins.
SAME = ("objects_picked", "attempts", "cycles", "end_state", "end_reason", "given_up_spots")

pytestmark = pytest.mark.integration


def _opts(sim: bool, max_cycles: int = 12) -> RunOptions:
    return RunOptions(sim=sim, scenario=1, seed=0, max_cycles=max_cycles, speed_factor=SPEED)


def _sim_run(system: str, out: Path, record: Path | None = None) -> dict:
    cfg = load_system(CONFIGS / system)
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=SPEED)
    if record is not None:
        devices.camera = RecordingCamera(devices.camera, record,
                                         depth_unit_m=depth_unit_for(cfg.camera.depth_range_m[1]),
                                         camera_model=cfg.camera.model)
    return run_cell(cfg, devices, _opts(True), out)


def _emulated_run(system: str, tmp: Path, replay: Path | None = None, on_cycle=None):
    cfg = load_system(CONFIGS / system)
    with start_emulators(cfg, scenario=1, seed=0, speed_factor=SPEED, vendor_ports=False,
                         replay=replay) as emulated:
        wired = load_system(emulated.write_config(tmp / "emulated.yaml"))
        devices = build_devices(wired, sim=False, scenario=1, seed=0, speed_factor=SPEED)
        report = run_cell(wired, devices, _opts(False), tmp / "run",
                          on_cycle=(lambda rec, ctl: on_cycle(rec, ctl, emulated)) if on_cycle else None)
        return report, emulated, devices


def test_system1_through_elite_and_ainstec_sdk_matches_the_twins(tmp_path):
    reference = _sim_run("system1.yaml", tmp_path / "sim")
    report, emulated, _ = _emulated_run("system1.yaml", tmp_path)
    assert report["sim"] is False and report["end_state"] == "done"
    assert {k: report[k] for k in SAME} == {k: reference[k] for k in SAME}
    assert report["objects_picked"] == reference["objects_total"] == emulated.sim.objects_placed
    assert len(report["perception_ms"]) == report["cycles"]


def test_system2_through_dobot_and_a_replayed_recording_matches_the_twins(tmp_path):
    recording = tmp_path / "frames"
    reference = _sim_run("system2.yaml", tmp_path / "sim", record=recording)
    report, emulated, _ = _emulated_run("system2.yaml", tmp_path, replay=recording)
    assert report["end_state"] == "done"
    assert {k: report[k] for k in SAME} == {k: reference[k] for k in SAME}
    assert report["objects_picked"] == reference["objects_total"] == emulated.sim.objects_placed


def test_dropped_connection_mid_move_faults_the_cell_until_reset(tmp_path):
    def drop_during_next_move(rec, ctl, emulated):
        if rec.cycle == 1:
            emulated.servers[0].drop_connections(0.05)  # the arm emulator

    report, emulated, devices = _emulated_run("system2.yaml", tmp_path / "a",
                                              replay=_record_system2(tmp_path),
                                              on_cycle=drop_during_next_move)
    assert report["end_state"] == "fault"
    assert "ConnectionLost" in report["end_reason"] or "connection" in report["end_reason"].lower()
    assert report["objects_picked"] <= 1
    # The fault is latched in the driver: nothing moves until an explicit reset.
    assert devices.arm.get_status().state is ArmState.FAULT


def _record_system2(tmp: Path) -> Path:
    recording = tmp / "frames"
    _sim_run("system2.yaml", tmp / "sim", record=recording)
    return recording


def test_emulate_refuses_a_realsense_without_a_recording():
    with pytest.raises(EmulateError, match="--replay"):
        start_emulators(load_system(CONFIGS / "system2.yaml"), scenario=1, seed=0,
                        speed_factor=SPEED, vendor_ports=False)


def test_cell_emulate_and_cell_run_from_the_command_line(tmp_path):
    """`cell emulate --write-config` in one process, `cell run` on its file in another."""
    wired = tmp_path / "system1-emulated.yaml"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    emulate = subprocess.Popen(
        [sys.executable, "-m", "cell.cli", "emulate", "--config", str(CONFIGS / "system1.yaml"),
         "--ephemeral-ports", "--speed", str(SPEED), "--write-config", str(wired)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = emulate.stdout.readline()
            lines.append(line)
            if "ready" in line or emulate.poll() is not None:
                break
        assert "emulate: ready" in lines[-1], "".join(lines)
        run = subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(wired),
                              "--control", "127.0.0.1:0", "--out", str(tmp_path / "run")], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=240)
        assert run.returncode == 0, run.stdout + run.stderr
        report = json.loads((tmp_path / "run" / "report.json").read_text())
        assert report["end_state"] == "done" and report["objects_picked"] == 5
    finally:
        emulate.send_signal(signal.SIGINT)
        out, _ = emulate.communicate(timeout=30)
    assert emulate.returncode == 0
    assert "5 object(s) placed in the bin" in out


def test_run_against_an_absent_controller_fails_within_its_timeout(tmp_path, config_copy):
    """No controller listening: connect gives up with a clear error, nothing moves."""
    path = config_copy / "system2.yaml"
    text = path.read_text().replace("options: {host: 192.168.5.1}",
                                    "options: {host: 127.0.0.1, port: 1, feedback_port: 2}")
    path.write_text(text.replace("driver: realsense", "driver: replay")
                    .replace('options: {serial: ""}', f"options: {{path: {tmp_path}}}"))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(path),
                           "--control", "127.0.0.1:0", "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert time.monotonic() - t0 < 60
    assert proc.returncode == 1 and "Traceback" not in proc.stderr + proc.stdout
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["end_state"] == "fault" and report["attempts"] == 0
    assert "127.0.0.1" in report["end_reason"]

