"""`cell calibrate-table`: the camera pose from one frame's table plane (a camera with no
robot), checked against the twin's known hand-eye pose."""

import json

import numpy as np
import pytest
from PIL import Image

from cell.cli import EXIT_FAILED, EXIT_OK, main
from cell.config import load_system
from cell.record import record_frames
from cell.wiring import T_base_cam_of, pick_area_of
from simulators.scenarios import make_world
from tests.conftest import CONFIGS

SYSTEM2 = CONFIGS / "system2.yaml"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "twin"
    record_frames(load_system(SYSTEM2), sim=True, frames=1, out=out, scenario=1, seed=0)
    return out


def project(T_base_cam, K, p_base):
    T = np.linalg.inv(T_base_cam)
    p = np.atleast_2d(p_base) @ T[:3, :3].T + T[:3, 3]
    return np.column_stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]])


def calibrate(capsys, *args):
    rc = main(["calibrate-table", "--config", str(SYSTEM2), *map(str, args), "--json"])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc == EXIT_OK else None), cap.err


def test_the_twins_table_and_pose_come_back(recording, tmp_path, capsys):
    """The twin's table is tilted (0.2–0.8°, scenarios.py): the new base z is that
    table's normal, the camera's height above it is the true one, x keeps the template's
    heading, and the principal point's table point lands at the pick area's centre."""
    cfg = load_system(SYSTEM2)
    T_true = T_base_cam_of(cfg)
    world = make_world(1, 0)
    rc, result, _ = calibrate(capsys, "--frames", recording, "--out", tmp_path / "s.yaml")
    assert rc == EXIT_OK
    T = np.array(result["T_base_cam"])
    normal_cam = T_true[:3, :3].T @ world.table_normal  # the table's normal, camera frame
    assert np.degrees(np.arccos(T[2, :3] @ normal_cam)) < 0.15
    height = (T_true[:3, 3] - world.table_point) @ world.table_normal
    assert result["camera_height_m"] == pytest.approx(height, abs=0.002)
    heading = [np.degrees(np.arctan2(M[1, 2], M[0, 2])) for M in (T, T_true)]  # optical axis
    assert heading[0] == pytest.approx(heading[1], abs=0.05)
    K = np.array([[640.0, 0, 639.5], [0, 640.0, 359.5], [0, 0, 1]])
    area = pick_area_of(cfg)
    centre = np.array([*(0.5 * (area.min_m[:2] + area.max_m[:2])), 0.0])
    np.testing.assert_allclose(project(T, K, centre)[0], [K[0, 2], K[1, 2]], atol=0.5)
    written = load_system(tmp_path / "s.yaml")  # a system file that loads, template's pick area
    np.testing.assert_allclose(T_base_cam_of(written), T, atol=1e-5)
    assert written.system.pick_area == cfg.system.pick_area


def test_a_polygon_on_the_table_becomes_the_pick_area(recording, tmp_path, capsys):
    """The template's pick-area corners, as pixels, anchored at its centre's pixel: the
    true pose and the same pick area come back, and `cell detect` runs on the new file."""
    cfg = load_system(SYSTEM2)
    T_true, area = T_base_cam_of(cfg), pick_area_of(cfg)
    meta = json.loads((recording / "meta.json").read_text())
    k = meta["intrinsics"]
    K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]])
    (x0, y0), (x1, y1) = area.min_m[:2], area.max_m[:2]
    corners = project(T_true, K, np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]]))
    centre = project(T_true, K, np.array([[(x0 + x1) / 2, (y0 + y1) / 2, 0]]))[0]
    rc, result, _ = calibrate(capsys, "--frames", recording, "--polygon",
                              *[f"{u:.2f},{v:.2f}" for u, v in corners],
                              "--anchor-px", *np.round(centre, 2), "--out", tmp_path / "s.yaml")
    assert rc == EXIT_OK
    # the true pose, but for the table's tilt (up to 0.8° over the half-metre to the camera)
    np.testing.assert_allclose(np.array(result["T_base_cam"])[:3, 3], T_true[:3, 3], atol=0.012)
    lo, hi = map(np.array, result["pick_area"])
    np.testing.assert_allclose(lo[:2], area.min_m[:2], atol=0.01)
    np.testing.assert_allclose(hi[:2], area.max_m[:2], atol=0.01)
    assert lo[2] == pytest.approx(-0.01) and hi[2] == pytest.approx(area.max_m[2])
    rc = main(["detect", "--config", str(tmp_path / "s.yaml"), "--frames", str(recording),
               "--out", str(tmp_path / "det")])
    row = json.loads((tmp_path / "det" / "detections.jsonl").read_text())
    assert rc == EXIT_OK and row["grasp"] is not None


def test_no_table_in_view_and_bad_arguments_say_why(recording, tmp_path, capsys):
    rec = tmp_path / "noise"
    rec.mkdir()
    meta = json.loads((recording / "meta.json").read_text())
    rng = np.random.default_rng(0)
    h, w = meta["intrinsics"]["height_px"], meta["intrinsics"]["width_px"]
    depth = rng.integers(3000, 15000, size=(h, w)).astype(np.uint16)  # 0.3-1.5 m of noise
    Image.fromarray(depth).save(rec / "d.png")
    (rec / "meta.json").write_text(json.dumps({"format": "cdrgp-frames-v1", "intrinsics": meta["intrinsics"],
                                               "depth_unit_m": 0.0001, "frames": [{"depth": "d.png"}]}))
    rc, _, err = calibrate(capsys, "--frames", rec, "--out", tmp_path / "s.yaml")
    assert rc == EXIT_FAILED and "largest plane holds only" in err
    rc, _, err = calibrate(capsys, "--frames", recording, "--polygon", "0,0", "10,10",
                           "--out", tmp_path / "s.yaml")
    assert rc == EXIT_FAILED and "at least 3" in err
    rc, _, err = calibrate(capsys, "--frames", recording, "--polygon", "0,0", "99999,0", "0,10",
                           "--out", tmp_path / "s.yaml")
    assert rc == EXIT_FAILED and "must lie in the" in err
    rc, _, err = calibrate(capsys, "--frames", recording, "--index", "3", "--out", tmp_path / "s.yaml")
    assert rc == EXIT_FAILED and "no frame 3" in err
    rc, _, err = calibrate(capsys, "--frames", recording, "--out", SYSTEM2)
    assert rc == EXIT_FAILED and "is the input system file" in err
    assert not (tmp_path / "s.yaml").exists()
