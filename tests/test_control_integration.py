"""`cell run --sim --wait` in a subprocess, operated through the `cell` commands from
another "terminal": start → pause → resume → stop → start → estop → reset → stop, then
Ctrl-C. While paused or e-stopped the arm twin (its joint positions, in the status) must
not move. Waiting for a state polls the API directly: a `cell status` process per poll
would miss short moves."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.conftest import CONFIGS, REPO

pytestmark = pytest.mark.integration
STILL_S = 0.5  # how long the arm is watched for motion


class Operator:
    def __init__(self, address: str):
        self.address = address

    def cell(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "cell.cli", *args, "--connect", self.address],
                              capture_output=True, text=True, cwd=REPO, timeout=60)

    def status(self) -> dict:
        proc = self.cell("status", "--json")
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    def command(self, name: str) -> str:
        proc = self.cell(name)
        assert proc.returncode == 0, f"cell {name}: {proc.stdout}{proc.stderr}"
        return proc.stdout

    def poll(self) -> dict:
        return httpx.get(f"http://{self.address}/api/status", timeout=10).json()

    def wait_for(self, cond, timeout_s: float = 90.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.poll()
            if cond(st):
                return st
            time.sleep(0.01)
        raise AssertionError(f"timed out; last status {st}")

    def arm_still(self) -> bool:
        q0 = self.poll()["arm"]["joint_positions_rad"]
        time.sleep(STILL_S)
        return self.poll()["arm"]["joint_positions_rad"] == q0


def moving(st: dict) -> bool:
    return st["arm"]["state"] == "moving" and any(st["arm"]["joint_velocity_rad_s"])


def test_operate_a_waiting_cell_from_the_command_line(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config",
                             str(CONFIGS / "system2.yaml"), "--sim", "--wait", "--speed", "5",
                             "--control", "127.0.0.1:0", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        for line in proc.stdout:
            found = re.search(r"control API on http://(127\.0\.0\.1:\d+)/", line)
            if found:
                break
        else:
            pytest.fail(f"`cell run` printed no control address: {proc.stderr.read()}")
        op = Operator(found.group(1))
        st = op.wait_for(lambda s: s["arm"] is not None)
        assert st["state"] == "idle" and st["cycle"] == 0  # --wait: nothing starts by itself
        time.sleep(STILL_S)
        assert op.status()["state"] == "idle"

        # a command invalid now is refused, naming the state, exit code 3
        refused = op.cell("resume")
        assert refused.returncode == 3 and "resume refused in state idle" in refused.stderr

        op.command("start")
        op.wait_for(moving)
        assert "pause" in op.command("pause")
        st = op.wait_for(lambda s: s["state"] == "paused")
        assert st["paused_from"] and op.arm_still(), "the arm moved while paused"
        held = op.cell("pause")
        assert held.returncode == 3 and "in state paused" in held.stderr

        op.command("resume")
        op.wait_for(lambda s: s["state"] not in ("paused",))
        op.wait_for(moving)
        op.command("stop")
        st = op.wait_for(lambda s: s["state"] == "idle")
        assert st["objects_picked"] >= 1 and st["cycle"] == st["attempts"]  # each cycle finished
        assert st["arm"]["state"] == "idle" and op.arm_still()
        assert proc.poll() is None  # stop idles, it does not exit

        cycles = st["cycle"]
        op.command("start")
        op.wait_for(lambda s: s["cycle"] > cycles and moving(s))
        op.command("estop")
        st = op.status()
        assert st["state"] == "estopped" and st["arm"]["state"] == "estop"
        assert not any(st["arm"]["joint_velocity_rad_s"])
        assert op.arm_still(), "the arm moved while e-stopped"
        refused = op.cell("start")
        assert refused.returncode == 3 and "start refused in state estopped" in refused.stderr
        assert op.arm_still()

        op.command("reset")
        st = op.wait_for(lambda s: s["state"] == "idle")
        assert st["arm"]["state"] == "idle" and st["end_reason"] == ""
        op.command("stop")
        st = op.status()
        assert st["state"] == "idle" and op.arm_still()

        proc.send_signal(signal.SIGINT)  # Ctrl-C in the `cell run` terminal: stop, then exit
        rest, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "stopping once this cycle is finished" in rest and "Traceback" not in err
    report = json.loads((out / "report.json").read_text())
    assert report["end_state"] == "stopped" and report["objects_picked"] == st["objects_picked"]
    log = (out / "cell.log").read_text()
    for step in (" -> paused", "paused -> ", "estopped -> homing", "capturing -> idle"):
        assert step in log
