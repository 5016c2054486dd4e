"""`cell detect`: perception and the cell's grasp choice on recordings (a `cell record`
folder, a RealSense .db3, a hand-made folder), with no arm or gripper."""

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from cell.cli import EXIT_CONFIG, EXIT_FAILED, EXIT_OK, main
from cell.config import load_system
from cell.record import record_frames
from hal.cameras.recording import read_recording
from simulators.realsense_recording import record_db3
from simulators.scenarios import make_world
from tests.conftest import CONFIGS

SYSTEM2 = str(CONFIGS / "system2.yaml")
SCENARIO, SEED = 6, 3  # touching blocks: the contact split and the grasp planner both matter


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two D455 twin frames of one scene, as `cell record --sim` writes them."""
    out = tmp_path_factory.mktemp("rec") / "twin"
    record_frames(load_system(SYSTEM2), sim=True, frames=2, out=out, scenario=SCENARIO, seed=SEED)
    return out


def detect(capsys, *args) -> tuple[int, list[dict], str]:
    rc = main(["detect", "--config", SYSTEM2, *map(str, args)])
    cap = capsys.readouterr()
    return rc, [json.loads(line) for line in cap.out.splitlines() if line.startswith("{")], cap.err


@pytest.fixture(scope="module")
def folder_run(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("det")
    rc = main(["detect", "--config", SYSTEM2, "--frames", str(recording), "--out", str(out)])
    rows = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    return rc, rows, out


def test_labels_overlay_top_view_and_a_json_row_per_frame(folder_run, recording):
    rc, rows, out = folder_run
    assert rc == EXIT_OK
    assert [r["frame"] for r in rows] == [0, 1]
    frame = next(read_recording(recording))
    n_objects = len(make_world(SCENARIO, SEED).objects)
    for row in rows:
        stem = out / f"frame_{row['frame']:06d}"
        labels = np.asarray(Image.open(f"{stem}_instances.png"))
        assert labels.dtype == np.uint16 and labels.shape == frame.depth_m.shape
        ids = [i["id"] for i in row["instances"]]
        assert ids == list(range(1, len(ids) + 1))  # SC order from 1
        assert sorted(set(np.unique(labels)) - {0}) == ids
        for inst in row["instances"]:  # one pixel per cloud point of the instance
            assert np.count_nonzero(labels == inst["id"]) == inst["n_points"]
            assert -1 <= inst["sc"] <= 1 and len(inst["center_m"]) == 3
            assert inst["cut_by_side"] is False  # side_cut_voxels is off by default
        # every block of the scene found, and the chosen grasp on one scoring >= C_theta
        assert sum(i["sc"] >= 0.5 for i in row["instances"]) == n_objects
        chosen = row["grasp"]["instance"]
        assert row["instances"][chosen - 1]["sc"] >= 0.5
        assert row["timings_ms"]["total"] > row["timings_ms"]["network"] > 0
        overlay = Image.open(f"{stem}_overlay.png")
        assert overlay.size == (frame.depth_m.shape[1], frame.depth_m.shape[0])
        assert Image.open(f"{stem}_top.png").mode == "RGB"


def test_a_db3_gives_the_frames_the_folder_gives(folder_run, recording, tmp_path, capsys):
    _, folder_rows, _ = folder_run
    db3 = record_db3(read_recording(recording), tmp_path / "twin.db3", depth_unit_m=0.0001)
    rc, rows, _ = detect(capsys, "--frames", db3, "--index", "1", "--out", tmp_path / "o", "--json")
    assert rc == EXIT_OK
    assert [r["frame"] for r in rows] == [1]  # --index I: that frame only
    want = folder_rows[1]
    # the .db3 holds depth in 0.1 mm steps: a voxel at a height threshold may flip
    # (perception.floors), so an instance's size agrees within 2 %
    np.testing.assert_allclose([i["n_points"] for i in rows[0]["instances"]],
                               [i["n_points"] for i in want["instances"]], rtol=0.02)
    assert rows[0]["grasp"]["instance"] == want["grasp"]["instance"]
    np.testing.assert_allclose(rows[0]["grasp"]["tcp_m"], want["grasp"]["tcp_m"], atol=2e-3)


def hand_made(recording, out, **intrinsics_changes):
    """The recording as someone would write it by hand: millimetre depth PNGs under
    their own names, librealsense intrinsics names, no serial, stamps, pose or has_color."""
    out.mkdir()
    meta = json.loads((recording / "meta.json").read_text())
    k = meta["intrinsics"]
    frames = []
    for i, f in enumerate(meta["frames"]):
        depth = np.asarray(Image.open(recording / f["depth"])).astype(np.float64) * meta["depth_unit_m"]
        Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(out / f"{i:06d}-depth.png")
        shutil.copy(recording / f["color"], out / f"{i:06d}-color.png")
        frames.append({"depth": f"{i:06d}-depth.png", "color": f"{i:06d}-color.png"})
    intrinsics = {"width": k["width_px"], "height": k["height_px"], "fx": k["fx"], "fy": k["fy"],
                  "ppx": k["cx"], "ppy": k["cy"], "model": "brown_conrady", "coeffs": [0.0] * 5,
                  **intrinsics_changes}
    (out / "meta.json").write_text(json.dumps({"format": "cdrgp-frames-v1", "intrinsics": intrinsics,
                                               "depth_unit_m": 0.001, "frames": frames}))
    return out


def test_a_hand_made_folder_with_realsense_names(folder_run, recording, tmp_path, capsys):
    _, folder_rows, _ = folder_run
    frames = hand_made(recording, tmp_path / "hand")
    rc, rows, _ = detect(capsys, "--frames", frames, "--index", "0-0", "--out", tmp_path / "o", "--json")
    assert rc == EXIT_OK and len(rows) == 1
    want = folder_rows[0]
    assert len(rows[0]["instances"]) == len(want["instances"])
    assert rows[0]["grasp"]["instance"] == want["grasp"]["instance"]


@pytest.mark.parametrize("change, key", [
    ({"coeffs": [0.1, 0, 0, 0, 0]}, "intrinsics.coeffs"),
    ({"model": "fisheye"}, "intrinsics.model"),
    ({"ppx": 5000.0}, "principal point"),
    ({"width": "1280"}, "intrinsics.width"),
])
def test_a_bad_hand_made_folder_names_the_key(recording, tmp_path, capsys, change, key):
    frames = hand_made(recording, tmp_path / "hand", **change)
    rc, rows, err = detect(capsys, "--frames", frames, "--out", tmp_path / "o")
    assert rc == EXIT_FAILED and not rows
    assert key in err and "Traceback" not in err


def test_bad_arguments_are_refused_with_the_reason(recording, tmp_path, capsys):
    rc, _, err = detect(capsys, "--frames", recording, "--index", "3-1", "--out", tmp_path / "o")
    assert rc == EXIT_CONFIG and "--index" in err
    rc, _, err = detect(capsys, "--frames", recording, "--index", "5", "--out", tmp_path / "o")
    assert rc == EXIT_FAILED and "holds 2 frame(s)" in err
    rc, _, err = detect(capsys, "--frames", recording, "--set", "no_such=1", "--out", tmp_path / "o")
    assert rc == EXIT_CONFIG and "no_such" in err
    rc, _, err = detect(capsys, "--frames", tmp_path / "nothing", "--out", tmp_path / "o")
    assert rc == EXIT_FAILED and "not a recording" in err


def test_a_frame_perception_refuses_gets_an_error_row_and_the_next_goes_on(recording, tmp_path,
                                                                          capsys):
    """Frame 0 emptied (no returns at all): its row says why, frame 1 is still detected."""
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    meta = json.loads((rec / "meta.json").read_text())
    Image.fromarray(np.zeros((720, 1280), np.uint16)).save(rec / meta["frames"][0]["depth"])
    rc, rows, err = detect(capsys, "--frames", rec, "--out", tmp_path / "o", "--json")
    assert rc == EXIT_FAILED and "refused 1 frame(s)" in err
    assert "error" in rows[0] and rows[1]["grasp"] is not None


def test_cell_run_sim_says_it_replaces_a_replay_camera_by_the_twin(recording, tmp_path, capsys):
    text = (CONFIGS / "system2.yaml").read_text().replace(
        "  driver: realsense\n  options: {serial: \"\"}",
        f"  driver: replay\n  options: {{path: {recording}}}")
    assert "driver: replay" in text
    config = tmp_path / "replay.yaml"
    text = text.replace("../models/boxes/policy.pt", str(CONFIGS.parent / "models/boxes/policy.pt"))
    config.write_text(text.replace("name: ", f"models_dir: {CONFIGS}\nname: ", 1))
    rc = main(["run", "--config", str(config), "--sim", "--max-cycles", "1", "--speed", "inf",
               "--control", "127.0.0.1:0", "--out", str(tmp_path / "run")])
    cap = capsys.readouterr()
    err = cap.err
    assert rc == EXIT_OK, cap.out + err
    assert f"replaces the camera's `driver: replay` ({recording})" in err and "cell detect" in err


def test_bench_perception_times_a_recording_beside_the_twin_frames(recording, capsys):
    rc = main(["bench", "perception", "--camera", SYSTEM2, "--frames", "1", "--recording",
               str(recording), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == EXIT_OK
    rec = out["recording"]
    assert rec["frames"] == 1 and rec["voxels_p50"] > 1000 and out["voxels_p50"] > 1000
    for stages in (out["stages_ms"], rec["stages_ms"]):
        assert {"deproject", "network", "clustering", "total"} <= set(stages)
    assert out["total_ratio"] == pytest.approx(rec["stages_ms"]["total"]["p50"]
                                               / out["stages_ms"]["total"]["p50"], abs=0.01)
    rc = main(["bench", "perception", "--camera", SYSTEM2, "--frames", "1", "--recording",
               str(recording / "nothing")])
    assert rc == EXIT_FAILED and "not a recording" in capsys.readouterr().err


def test_bench_perception_names_a_recorded_frame_perception_refuses(recording, tmp_path, capsys):
    """A frame of another pose (here: no returns) is a one-line error with its index and
    exit 1, not a traceback."""
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    meta = json.loads((rec / "meta.json").read_text())
    Image.fromarray(np.zeros((720, 1280), np.uint16)).save(rec / meta["frames"][1]["depth"])
    rc = main(["bench", "perception", "--camera", SYSTEM2, "--frames", "2", "--recording",
               str(rec)])
    err = capsys.readouterr().err
    assert rc == EXIT_FAILED and f"{rec}: frame 1: perception refuses it" in err
    assert "Traceback" not in err and "--recording-config" in err
