"""Sweeps on worker processes or Ray (cell/fanout.py) give the serial run's rows, and their
progress bars (cell/progress.py) show on a terminal only, never in --json output."""

from __future__ import annotations

import hashlib
import json
import os
import select
import socket
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest

from cell.bench import bench_sim
from cell.cli import EXIT_CONFIG, main
from cell.evaluate import TEST_SEED, eval_segmentation
from cell.fanout import map_ordered
from cell.wiring import capture_rig_of_system
from simulators.dataset import generate_dataset
from simulators.realism import Realism

REPO = Path(__file__).resolve().parents[1]
SYSTEM2 = REPO / "configs" / "system2.yaml"
# The cheapest real sweep: 2 D455 scenes, the geometric baseline (~0.1 s a scene).
SEGMENTATION = ["eval", "segmentation", "--camera", "realsense_d455", "--method", "baseline",
                "--scenes", "2", "--realism", "off"]


def _cli(*args: str, pty: bool = False, prelude: str = "") -> tuple[int, str, str]:
    """`cell ARGS` in a subprocess: exit code, stdout, and stderr (a pseudo-terminal with
    `pty`, a pipe without)."""
    cmd = [sys.executable, "-c", f"import sys; {prelude}from cell.cli import main; "
           f"sys.exit(main(sys.argv[1:]))", *args]
    if not pty:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
        return proc.returncode, proc.stdout, proc.stderr
    master, slave = os.openpty()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=slave, cwd=REPO)
    os.close(slave)
    terminal, deadline = b"", time.monotonic() + 300
    while time.monotonic() < deadline:
        if not select.select([master], [], [], 1.0)[0]:
            continue
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO: the command closed the terminal
            break
        if not data:
            break
        terminal += data
    os.close(master)
    out = proc.stdout.read().decode()
    proc.wait(timeout=60)
    return proc.returncode, out, terminal.decode(errors="replace")


def _sha256s(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


# ---------------------------------------------------------------- progress
def test_progress_bar_on_a_terminal_only_and_never_in_json():
    rc, out, terminal = _cli(*SEGMENTATION, pty=True)
    assert rc == 0 and "2/2" in terminal and "scene" in terminal  # the bar, on stderr
    assert out.startswith("method: baseline") and "2/2" not in out
    rc, out, terminal = _cli(*SEGMENTATION, "--json", pty=True)
    assert rc == 0 and json.loads(out)["n_scenes"] == 2
    assert "2/2" not in terminal and "%|" not in terminal
    rc, out, err = _cli(*SEGMENTATION)  # stderr a pipe: no bar
    assert rc == 0 and "%|" not in err and "2/2" not in err


# ---------------------------------------------------------------- --workers
def test_map_ordered_keeps_the_order_of_the_items():
    items = [3, 1, 2, 0]
    assert list(map_ordered(abs, items)) == items
    assert list(map_ordered(partial(pow, 2), items, workers=2)) == [8, 2, 4, 1]


def test_segmentation_on_two_workers_gives_the_serial_figures():
    run = partial(eval_segmentation, SYSTEM2, "baseline", 6, 3, TEST_SEED)
    serial, parallel = run(), run(workers=2)
    assert serial.pop("timing")["ms_per_scene"] > 0 and parallel.pop("timing")
    assert json.dumps(serial) == json.dumps(parallel)


def test_dataset_on_two_workers_writes_the_serial_files(tmp_path):
    make = partial(generate_dataset, capture_rig_of_system(SYSTEM2), str(SYSTEM2), 6, 3, 10)
    make(tmp_path / "serial")
    make(tmp_path / "parallel", map_scenes=partial(map_ordered, workers=2))
    assert len(_sha256s(tmp_path / "serial")) == 4  # 3 scenes + meta.json
    assert _sha256s(tmp_path / "serial") == _sha256s(tmp_path / "parallel")


@pytest.mark.integration
def test_bench_sim_on_two_workers_gives_the_serial_rows():
    run = partial(bench_sim, [str(SYSTEM2)], [1], [0, 1], float("inf"), "geometric")
    serial, parallel = run(), run(workers=2)
    assert [t["seed"] for t in serial.pop("timing")] == [0, 1]
    assert all(t["wall_s"] > 0 for t in parallel.pop("timing"))
    assert json.dumps(serial) == json.dumps(parallel)
    assert all(r["end_state"] == "done" for r in serial["runs"])


@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_a_bad_worker_count_is_refused(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*SEGMENTATION, "--workers", bad])
    assert exc.value.code == EXIT_CONFIG
    assert f"--workers: must be a whole number >= 1, got '{bad}'" in capsys.readouterr().err


# ---------------------------------------------------------------- --ray
@pytest.mark.integration
def test_a_local_ray_gives_the_serial_figures():
    rc, out, err = _cli(*SEGMENTATION, "--json", "--ray")
    assert rc == 0, err
    ray_result = json.loads(out)  # Ray's own messages stay on stderr
    serial = eval_segmentation(SYSTEM2, "baseline", 1, 2, TEST_SEED, realism=Realism.OFF)
    ray_result.pop("timing"), serial.pop("timing")
    assert json.dumps(ray_result) == json.dumps(serial)


def test_ray_missing_or_out_of_reach_is_a_clear_error():
    rc, out, err = _cli(*SEGMENTATION, "--ray", prelude="sys.modules['ray'] = None; ")
    assert rc == EXIT_CONFIG and "needs the ray package" in err and "Traceback" not in err
    with socket.socket() as s:  # a free port: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc, out, err = _cli(*SEGMENTATION, "--ray", f"127.0.0.1:{port}")
    assert rc == EXIT_CONFIG and "no Ray cluster reachable" in err and "Traceback" not in err
    assert out == ""


def test_a_config_error_in_a_worker_keeps_its_problems_and_is_a_config_error():
    """A system file that goes bad after the start reaches the sweep's workers: their
    ConfigError crosses the process pool whole (its problems, not the message split into
    characters) and `cell` says so in a few lines, exit 2, no traceback."""
    from cell.config import ConfigError, load_system

    missing = REPO / "configs" / "no-such-system.yaml"
    with pytest.raises(ConfigError) as err:
        list(map_ordered(load_system, [missing, missing], workers=2))
    assert len(err.value.problems) == 1 and "found no such file" in str(err.value)
    doomed = REPO / "configs" / f"gone-during-run-{os.getpid()}.yaml"
    doomed.write_text(SYSTEM2.read_text())
    # The parent reads the file, then it is removed: only the workers find it gone.
    prelude = ("import os, cell.config as c; load = c.load_system; "
               f"c.load_system = lambda p, *a, **k: (load(p, *a, **k), os.remove({str(doomed)!r}))[0]; ")
    try:
        rc, out, err_text = _cli("eval", "grasping", "--config", str(doomed), "--scenario", "1",
                                 "--episodes", "2", "--workers", "2", prelude=prelude)
    finally:
        doomed.unlink(missing_ok=True)
    assert rc == EXIT_CONFIG, err_text
    assert "a configuration read during the run is invalid (1 problem(s))" in err_text
    assert "found no such file" in err_text and "Traceback" not in err_text
