"""Full simulated cells for both systems, through the CLI and in process."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from cell.config import load_system
from cell.runner import RunOptions, run_cell
from cell.wiring import build_devices
from hal.base import ArmState
from tests.conftest import CONFIGS, REPO, with_perception

pytestmark = pytest.mark.integration
SYSTEMS = ["system1.yaml", "system2.yaml"]


def _run(name: str, scenario: int, seed: int, out, on_cycle=None, mutate=None, max_cycles=40):
    cfg = load_system(CONFIGS / name)
    devices = build_devices(cfg, sim=True, scenario=scenario, seed=seed, speed_factor=math.inf)
    if mutate is not None:
        mutate(devices)
    opts = RunOptions(sim=True, scenario=scenario, seed=seed, max_cycles=max_cycles, speed_factor=math.inf)
    return run_cell(cfg, devices, opts, out, on_cycle=on_cycle), devices


@pytest.mark.parametrize("name", SYSTEMS)
def test_cli_clears_scenario_1(name, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(CONFIGS / name), "--sim",
                           "--scenario", "1", "--seed", "0", "--speed", "inf", "--out", str(out),
                           "--control", "127.0.0.1:0"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "control API on http://127.0.0.1:" in proc.stdout  # served while it runs
    report = json.loads((out / "report.json").read_text())
    assert report["end_state"] == "done"
    assert report["objects_picked"] == report["objects_total"] >= 5
    assert report["attempts"] == report["objects_picked"] and report["grasp_success_rate"] == 1.0
    for key in ("system", "scenario", "seed", "wall_s", "sim_s", "perception_ms", "planning_ms"):
        assert key in report
    assert report["sim_s"] > 0 and len(report["perception_ms"]) == report["cycles"]
    cycles = [json.loads(line) for line in (out / "cycles.jsonl").read_text().splitlines()]
    assert [c["cycle"] for c in cycles] == list(range(1, report["cycles"] + 1))
    assert sum(c["outcome"] == "placed" for c in cycles) == report["objects_picked"]
    assert cycles[-1]["outcome"] == "done"
    assert len(list(out.glob("cycle_*.png"))) == report["cycles"]
    log = (out / "cell.log").read_text()
    for step in ("capturing -> detecting", "grasping -> lifting", "placing -> retreating", "selecting -> done"):
        assert step in log
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("scenario", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("name", SYSTEMS)
def test_harder_scenarios_run_to_the_end(name, scenario, tmp_path):
    report, devices = _run(name, scenario, 0, tmp_path)
    assert report["end_state"] == "done", report["end_reason"]
    # the cell's count agrees with the world: what it says it placed is in the bin
    assert report["objects_picked"] == devices.sim.objects_placed
    assert report["attempts"] >= report["objects_picked"]
    assert len(devices.sim.world.objects_on_table()) == report["objects_total"] - report["objects_picked"]


def test_ungraspable_spot_is_given_up_after_the_configured_attempts(tmp_path):
    """A slippery object (it slides out on every lift) must not loop the cell forever."""

    def make_all_slippery(devices):
        for obj in devices.sim.world.objects:
            obj.slippery = True

    report, devices = _run("system1.yaml", 1, 0, tmp_path, mutate=make_all_slippery)
    n = report["objects_total"]
    limit = load_system(CONFIGS / "system1.yaml").system.cell.max_attempts_per_spot
    assert report["end_state"] == "done" and report["objects_picked"] == 0
    assert len(report["given_up_spots"]) == n and report["attempts"] == n * limit
    assert "gave up" in report["end_reason"]


def test_arm_fault_stops_the_cell_in_fault(tmp_path):
    def fault_after_first_cycle(rec, ctl):
        if rec.cycle == 1:
            ctl.dev.arm.inject_fault(4711, "joint 3 overcurrent")

    report, devices = _run("system2.yaml", 1, 0, tmp_path, on_cycle=fault_after_first_cycle)
    assert report["end_state"] == "fault"
    assert "4711" in report["end_reason"] and report["objects_picked"] == 1
    assert devices.arm.get_status().state is ArmState.FAULT


def test_max_cycles_bounds_a_run(tmp_path):
    report, _ = _run("system1.yaml", 1, 0, tmp_path, max_cycles=2)
    assert report["end_state"] == "max_cycles" and report["cycles"] == 2 and report["objects_picked"] == 2


@pytest.mark.parametrize("rim_z_m", [0.06, None])
def test_the_held_object_is_let_go_just_above_the_bins_rim(rim_z_m, tmp_path):
    """place.rim_z_m: carried to place.xyz, then straight down until the object's lowest
    seen point is 3 cm above the rim, the jaws open, straight back up before anything
    moves sideways (cell.place). Without it the jaws open at place.xyz."""

    from cell.place import RIM_CLEARANCE_M

    cfg = load_system(CONFIGS / "system2.yaml")
    cfg = replace(cfg, system=cfg.system.model_copy(
        update={"place": cfg.system.place.model_copy(update={"rim_z_m": rim_z_m})}))
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    events, bottoms = [], []
    open_jaws, execute = devices.gripper.open, devices.arm.execute

    def spy_open(*args, **kwargs):
        events.append(("open", devices.arm.get_tcp_pose()[2, 3]))
        return open_jaws(*args, **kwargs)

    def spy_execute(traj, *args, **kwargs):
        events.append((traj.label, None))
        return execute(traj, *args, **kwargs)

    devices.gripper.open, devices.arm.execute = spy_open, spy_execute

    def on_cycle(rec, ctl):
        if rec.outcome == "placed":
            inst = next(i for i in ctl.instances if i.instance_id == ctl.grasp.instance_id)
            hang = ctl.grasp.T_base_tcp[2, 3] - ctl.cloud.p_base[inst.point_idx, 2].min()
            opened = [z for (name, z), (prev, _) in zip(events[1:], events)
                      if name == "open" and prev in ("to_place", "into_bin")]
            bottoms.append(opened[-1] - hang)

    opts = RunOptions(sim=True, scenario=1, seed=0, max_cycles=3, speed_factor=math.inf)
    report = run_cell(cfg, devices, opts, tmp_path, on_cycle=on_cycle)
    assert report["objects_picked"] == 3 and len(bottoms) == 3
    names = [name for name, _ in events]
    place_z = cfg.system.place.xyz[2]
    if rim_z_m is None:
        assert "into_bin" not in names
        opened = [z for (name, z), (prev, _) in zip(events[1:], events) if prev == "to_place"]
        assert opened == pytest.approx([place_z] * 3, abs=1e-3)
    else:  # the scenario's blocks hang short: every one comes down
        assert bottoms == pytest.approx([rim_z_m + RIM_CLEARANCE_M] * 3, abs=2e-3)
        for k, name in enumerate(names):
            if name == "into_bin":
                assert names[k - 1] == "to_place" and names[k + 1:k + 3] == ["open", "out_of_bin"]


def test_what_may_hang_unseen_in_the_jaws_is_carried_at_the_lift_height(tmp_path):
    """System I scenario 5 seed 0 (stacks): the top object of a stack stops short of the
    table, so what it stands on may come along below it; the carry keeps the TCP at the
    lift height until over the bin, then comes straight down (cell.place.carry_over_z).
    An object seen down to the table goes over the bin in one joint move. (With the colour
    cue on: without it the geometric twin refuses the merged stack of the second cycle as
    off-centre, and four cycles pick one object; this test is about the carry.)"""
    cfg = with_perception(load_system(CONFIGS / "system1.yaml"), contact_colour_tol=0.05)
    devices = build_devices(cfg, sim=True, scenario=5, seed=0, speed_factor=math.inf)
    ends, execute, open_jaws = [], devices.arm.execute, devices.gripper.open

    def spy_execute(traj, *args, **kwargs):
        result = execute(traj, *args, **kwargs)
        ends.append((traj.label, devices.arm.get_tcp_pose()[:3, 3].copy()))
        return result

    def spy_open(*args, **kwargs):
        ends.append(("open", devices.arm.get_tcp_pose()[:3, 3].copy()))
        return open_jaws(*args, **kwargs)

    devices.arm.execute, devices.gripper.open = spy_execute, spy_open
    cycles = []

    def on_cycle(rec, ctl):
        if rec.outcome == "placed":
            k = max(i for i, (name, _) in enumerate(ends) if name == "to_place")
            cycles.append((rec.grasp.get("carry_over_z_m"), ends[k:k + 3]))

    opts = RunOptions(sim=True, scenario=5, seed=0, max_cycles=4, speed_factor=math.inf)
    report = run_cell(cfg, devices, opts, tmp_path, on_cycle=on_cycle)
    assert report["objects_picked"] == 4
    place = np.asarray(cfg.system.place.xyz)
    over = [c for c in cycles if c[0] is not None]
    assert over and len(over) < len(cycles)  # both kinds in this run
    for over_z, moves in cycles:
        names = [name for name, _ in moves]
        spot = moves[0][1]  # over the bin: place.xyz or a drop spot beside it (cell.place)
        assert np.linalg.norm(spot[:2] - place[:2]) < 0.06
        if over_z is None:
            assert names[:2] == ["to_place", "open"]
            assert spot[2] == pytest.approx(place[2], abs=2e-3)
        else:
            assert over_z > place[2] and names == ["to_place", "down_to_place", "open"]
            assert spot[2] == pytest.approx(over_z, abs=2e-3)
            assert np.allclose(moves[1][1], [*spot[:2], place[2]], atol=2e-3)


def test_a_carry_that_would_sweep_the_scene_goes_over_it(tmp_path):
    """System I scenario 5 seed 242: the straight joint move from the first lift to the bin
    would bring a finger near a mug standing on a can (in MuJoCo it swept the mug off and
    out of the pick area). The carry goes straight up until the held box clears the
    highest observed point, across, and down over the bin."""
    cfg = load_system(CONFIGS / "system1.yaml")
    devices = build_devices(cfg, sim=True, scenario=5, seed=242, speed_factor=math.inf)
    ends, execute = [], devices.arm.execute

    def spy_execute(traj, *args, **kwargs):
        result = execute(traj, *args, **kwargs)
        ends.append((traj.label, devices.arm.get_tcp_pose()[:3, 3].copy()))
        return result

    devices.arm.execute = spy_execute
    opts = RunOptions(sim=True, scenario=5, seed=242, max_cycles=1, speed_factor=math.inf)
    report = run_cell(cfg, devices, opts, tmp_path)
    assert report["objects_picked"] == 1
    names = [name for name, _ in ends]
    k = names.index("lift")
    assert names[k + 1:k + 4] == ["to_place_up", "to_place", "to_place_down"]
    lift, up, across, down = (p for _, p in ends[k:k + 4])
    assert np.allclose(up[:2], lift[:2], atol=2e-3) and up[2] > lift[2] + 0.02  # straight up
    assert across[2] == pytest.approx(up[2], abs=2e-3)
    assert down[2] == pytest.approx(cfg.system.place.xyz[2], abs=2e-3)
