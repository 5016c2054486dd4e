"""Rerun visualisation (cell/viz.py, the `viz` extra): `--viz-save` writes a recording that
rerun's own reader (rerun.chunk.RrdReader) reads back with every entity once per cycle;
without the flags nothing imports rerun and the run is the same; without the extra the
flags are refused with one line and exit code 2."""

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.cli import EXIT_CONFIG, EXIT_OK, main
from cell.config import load_system
from cell.record import record_frames
from motion.robot import RobotModel, robot_spec_from_dict
from tests.conftest import CONFIGS, REPO

SYSTEM1, SYSTEM2 = str(CONFIGS / "system1.yaml"), str(CONFIGS / "system2.yaml")
# Logged once per cycle (cell/viz.py's docstring lists them).
PER_CYCLE = ["world/camera", "world/camera/image", "world/camera/image/depth",
             "world/camera/image/rgb", "world/cloud", "world/instances/points",
             "world/instances/centres", "world/grasps/candidates", "world/grasps/chosen",
             "world/tcp/planned", "world/tcp/executed", "world/arm", "cell/outcome",
             "timings/perception_ms", "timings/planning_ms", "timings/grasp_ms", "timings/wall_s",
             "timings/sim_s"]
# Differ between two runs of the same scene: measured wall-clock times.
TIMED = {"perception_ms", "planning_ms", "grasp_ms", "wall_s"}
# Run in a fresh interpreter: fails when rerun was imported.
NO_RERUN = ("import sys; from cell.cli import main; rc = main(sys.argv[1:]); "
            "assert 'rerun' not in sys.modules, 'rerun was imported'; sys.exit(rc)")
HIDE_RERUN = ("import sys; sys.modules['rerun'] = None; from cell.cli import main; "
              "sys.exit(main(sys.argv[1:]))")


def read_rrd(path: Path, timeline: str) -> dict[str, list[dict]]:
    """Entity path → its rows in timeline order: the timeline's value and each component
    column (the heavy image and point buffers left out)."""
    from rerun.chunk import RrdReader

    rows = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if timeline not in batch.schema.names:
            continue
        keep = [n for n in batch.schema.names if ":" in n and not n.endswith(
            (":buffer", ":blob", ":positions", ":colors"))]
        steps = batch.column(timeline).to_pylist()
        cols = {n: batch.column(n).to_pylist() for n in keep}
        for i, step in enumerate(steps):
            rows[chunk.entity_path.lstrip("/")].append(
                {timeline: step, **{n: v[i] for n, v in cols.items()}})
    return {k: sorted(v, key=lambda r: r[timeline]) for k, v in rows.items()}


def values(row: dict, component: str) -> list:
    """A row's component list; [] when it logged none (an empty batch has no column)."""
    return row.get(component) or []


def cell(tmp: Path, name: str, *extra: str, code: str = NO_RERUN) -> subprocess.CompletedProcess:
    """`cell run` of System I, scenario 1 seed 0 (the system file's), in a fresh process."""
    return subprocess.run([sys.executable, "-c", code, "run", "--config", SYSTEM1, "--sim",
                           "--out", str(tmp / name), "--control", "127.0.0.1:0", *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=600)


def untimed(out: Path) -> tuple[list[dict], dict]:
    cycles = [{k: v for k, v in json.loads(line).items() if k not in TIMED}
              for line in (out / "cycles.jsonl").read_text().splitlines()]
    report = json.loads((out / "report.json").read_text())
    return cycles, {k: v for k, v in report.items() if k not in TIMED}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viz")
    plain = cell(tmp, "plain")
    # The command: cell run --config configs/system1.yaml --sim --viz-save runs/s1.rrd
    viz = cell(tmp, "viz", "--viz-save", str(tmp / "runs" / "s1.rrd"),
               code="import sys; from cell.cli import main; sys.exit(main(sys.argv[1:]))")
    return tmp, plain, viz


@pytest.mark.integration
def test_without_the_flags_nothing_imports_rerun_and_the_run_is_the_same(runs):
    tmp, plain, viz = runs
    assert plain.returncode == EXIT_OK, plain.stderr
    assert viz.returncode == EXIT_OK, viz.stderr
    cycles, report = untimed(tmp / "plain")
    assert report["end_state"] == "done" and report["objects_picked"] == 5
    assert untimed(tmp / "viz") == (cycles, report)


@pytest.mark.integration
def test_viz_save_records_every_entity_once_per_cycle(runs):
    tmp, _, viz = runs
    assert viz.returncode == EXIT_OK, viz.stderr
    cycles = [json.loads(line) for line in (tmp / "viz" / "cycles.jsonl").read_text().splitlines()]
    report = json.loads((tmp / "viz" / "report.json").read_text())
    numbers = [c["cycle"] for c in cycles]
    assert numbers == list(range(1, report["cycles"] + 1)) and len(numbers) >= 2
    rows = read_rrd(tmp / "runs" / "s1.rrd", "cycle")
    for path in PER_CYCLE:
        assert [r["cycle"] for r in rows.get(path, [])] == numbers, path
    # what was logged is the cycle's own data
    assert [r["Scalars:scalars"] for r in rows["timings/perception_ms"]] == \
        [[ms] for ms in report["perception_ms"]]
    assert [len(values(r, "Points3D:labels")) for r in rows["world/instances/centres"]] == \
        [c["n_instances"] for c in cycles]
    for c, boxes, planned, executed, candidates in zip(
            cycles, rows["world/grasps/chosen"], rows["world/tcp/planned"],
            rows["world/tcp/executed"], rows["world/grasps/candidates"]):
        picked = c["outcome"] == "placed"
        assert len(values(boxes, "Boxes3D:half_sizes")) == (2 if picked else 0), c
        assert values(planned, "LineStrips3D:labels") == (["transit", "descend"] if picked else [])
        if picked:  # the approach, the grasp's lift, the carry to the bin
            moves = set(values(executed, "LineStrips3D:labels"))
            assert {"transit", "descend", "lift", "to_place"} <= moves
            labels = values(candidates, "LineStrips3D:labels")
            assert any(": feasible, quality" in text for text in labels)
    res = load_system(SYSTEM1).camera.resolution
    assert all(r["Pinhole:resolution"] == [[float(res.width), float(res.height)]]
               for r in rows["world/camera/image"])
    assert all((r["DepthImage:format"][0]["width"], r["DepthImage:format"][0]["height"])
               == (res.width, res.height) for r in rows["world/camera/image/depth"])
    model = RobotModel(robot_spec_from_dict(load_system(SYSTEM1).robot.model_dump()))
    assert all(len(r["Capsules3D:lengths"]) == len(model.capsule_names) for r in rows["world/arm"])
    # the last cycle ends at home (nothing left to pick): each capsule from p0 along its
    # rotated +z by its length reaches p1
    p0, p1, radius = model.capsule_arrays(model.spec.home_rad)
    last = rows["world/arm"][-1]
    ends = np.array(last["Capsules3D:translations"]) + Rotation.from_quat(
        last["Capsules3D:quaternions"]).apply([0.0, 0.0, 1.0]) * np.array(
        last["Capsules3D:lengths"])[:, None]
    assert np.allclose(last["Capsules3D:translations"], p0, atol=1e-6)
    assert np.allclose(ends, p1, atol=1e-5) and np.allclose(last["Capsules3D:radii"], radius)
    states = [r["TextLog:text"][0] for r in rows["cell/state"]]
    assert states[:4] == ["idle", "homing", "capturing", "detecting"] and states[-1] == "done"
    assert states.count("capturing") == len(cycles)


def test_without_the_extra_the_flags_exit_2_with_one_line(tmp_path):
    for extra in (["--viz"], ["--viz-save", str(tmp_path / "x.rrd")]):
        done = cell(tmp_path, "out", *extra, code=HIDE_RERUN)
        assert done.returncode == EXIT_CONFIG
        assert done.stderr == "cell: --viz needs the viz extra: pip install -e '.[viz]'\n"
        assert done.stdout == "" and not (tmp_path / "out").exists()  # nothing started
    done = subprocess.run([sys.executable, "-c", HIDE_RERUN, "eval", "grasping", "--config",
                           SYSTEM1, "--scenario", "1", "--viz"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert (done.returncode, done.stderr) == (EXIT_CONFIG, "cell: --viz needs the viz extra: "
                                                           "pip install -e '.[viz]'\n")


@pytest.mark.integration
def test_cell_detect_records_each_frame(tmp_path, capsys):
    frames = tmp_path / "twin"
    record_frames(load_system(SYSTEM2), sim=True, frames=2, out=frames, scenario=6, seed=2)
    rc = main(["detect", "--config", SYSTEM2, "--frames", str(frames), "--out",
               str(tmp_path / "det"), "--json", "--viz-save", str(tmp_path / "d.rrd")])
    assert rc == EXIT_OK
    found = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    rows = read_rrd(tmp_path / "d.rrd", "frame")
    for path in ("world/camera/image/depth", "world/cloud", "world/instances/centres",
                 "world/grasps/candidates", "world/grasps/chosen"):
        assert [r["frame"] for r in rows[path]] == [0, 1], path
    assert [len(values(r, "Points3D:labels")) for r in rows["world/instances/centres"]] == \
        [len(f["instances"]) for f in found]
    assert [len(values(r, "Boxes3D:half_sizes")) for r in rows["world/grasps/chosen"]] == \
        [0 if f["grasp"] is None else 2 for f in found]


def test_eval_segmentation_records_each_scene(tmp_path, capsys):
    rc = main(["eval", "segmentation", "--camera", "realsense_d455", "--method", "cdrgp",
               "--scenario", "6", "--scenes", "2", "--json", "--viz-save", str(tmp_path / "e.rrd")])
    assert rc == EXIT_OK
    result = json.loads(capsys.readouterr().out)
    files = sorted(p.name for p in tmp_path.glob("e-*.rrd"))
    assert files == ["e-system2-scenario6-seed200000.rrd", "e-system2-scenario6-seed200001.rrd"]
    rows = read_rrd(tmp_path / files[0], "scene")
    for path in ("world/cloud", "world/ground_truth", "world/instances/cdrgp/points",
                 "world/instances/cdrgp/centres"):
        assert [r["scene"] for r in rows[path]] == [200000], path
    assert len(values(rows["world/instances/cdrgp/centres"][0], "Points3D:labels")) > 0
    assert result["n_scenes"] == 2
