"""cdrgp-frames-v1 recordings: writer/reader round trip, corrupt files, the recording
camera wrapper, the replay camera and `cell record`."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from cell.config import load_system
from cell.record import record_frames
from cell.wiring import T_base_cam_of, camera_spec_of
from hal.base import CameraIntrinsics
from hal.cameras.recording import FORMAT, FrameWriter, RecordingCamera, read_recording
from hal.cameras.replay import ReplayCamera
from hal.errors import DeviceError, ProtocolError
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from simulators.scenarios import make_world
from tests.conftest import CONFIGS

UNIT = 0.001


@pytest.fixture(scope="module")
def system2():
    return load_system(CONFIGS / "system2.yaml")


@pytest.fixture
def twin(system2):
    """The D455 twin at 160×90 (a small image keeps the tests quick)."""
    spec = camera_spec_of(system2)
    spec = dataclasses.replace(spec, intrinsics=CameraIntrinsics(160, 90, 80.0, 80.0, 79.5, 44.5))
    sim = SimContext(world=make_world(1, 0), speed_factor=float("inf"), seed=3)
    cam = SimCamera(spec, T_base_cam_of(system2), {"serial": "twin-7"}, sim)
    cam.connect()
    return cam, sim


def twin_frames(twin, n):
    cam, sim = twin
    frames = []
    for _ in range(n):
        frames.append(cam.capture())
        sim.advance(0.25)
    return frames


def assert_same_frame(got, want, unit=UNIT):
    assert got.intrinsics == want.intrinsics
    assert got.stamp_s == pytest.approx(want.stamp_s)
    assert got.serial == want.serial
    assert got.depth_m.dtype == np.float32
    assert np.array_equal(got.depth_m > 0, want.depth_m > 0)
    assert np.abs(got.depth_m - want.depth_m).max() <= unit / 2 + 1e-6
    assert np.array_equal(got.color, want.color)


def write(frames, out, **kw):
    with FrameWriter(out, **kw) as writer:
        for f in frames:
            writer.write(f)
    return out


def test_directory_round_trip_keeps_depth_colour_intrinsics_and_stamps(twin, tmp_path):
    frames = twin_frames(twin, 2)
    out = write(frames, tmp_path / "rec", camera_model="realsense_d455")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["format"] == FORMAT == "cdrgp-frames-v1"
    assert meta["camera_model"] == "realsense_d455" and meta["serial"] == "twin-7"
    assert meta["depth_unit_m"] == UNIT and meta["has_color"] is True
    assert [f["stamp_s"] for f in meta["frames"]] == [0.0, 0.25]
    with Image.open(out / "frame_000001_depth.png") as im:
        assert im.mode == "I;16"
        assert np.array_equal(np.asarray(im), np.round(frames[1].depth_m / UNIT).astype(np.uint16))
    got = list(read_recording(out))
    assert len(got) == 2
    for g, f in zip(got, frames):
        assert_same_frame(g, f)
        assert np.allclose(g.T_base_cam, f.T_base_cam)


def test_finer_depth_unit_is_kept(twin, tmp_path):
    frames = twin_frames(twin, 1)
    got = list(read_recording(write(frames, tmp_path / "rec", depth_unit_m=0.0001)))
    assert_same_frame(got[0], frames[0], unit=0.0001)


def test_corrupt_and_missing_files_name_the_file(twin, tmp_path):
    out = write(twin_frames(twin, 2), tmp_path / "rec")
    (out / "frame_000001_depth.png").write_bytes(b"not a png at all")
    frames = read_recording(out)
    next(frames)
    with pytest.raises(ProtocolError, match="frame_000001_depth.png"):
        next(frames)

    (out / "frame_000000_color.png").unlink()
    with pytest.raises(DeviceError, match="frame_000000_color.png not found"):
        next(read_recording(out))

    Image.fromarray(np.zeros((4, 4), np.uint16)).save(out / "frame_000000_depth.png")
    with pytest.raises(ProtocolError,
                       match=r"frame_000000_depth.png: expected a I;16 image of shape \(90, 160\)"):
        next(read_recording(out))

    (out / "meta.json").write_text("{ broken")
    with pytest.raises(ProtocolError, match="meta.json: not valid JSON"):
        read_recording(out)

    (out / "meta.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ProtocolError, match="format is 'something-else'"):
        read_recording(out)

    (out / "meta.json").write_text(json.dumps({"format": FORMAT, "frames": [{}]}))
    with pytest.raises(ProtocolError, match="malformed metadata"):
        read_recording(out)

    with pytest.raises(DeviceError, match="meta.json not found"):
        read_recording(tmp_path)
    with pytest.raises(DeviceError, match="not a recording"):
        read_recording(tmp_path / "nothing.png")


def test_writer_refuses_to_overwrite_a_recording(twin, tmp_path):
    out = write(twin_frames(twin, 1), tmp_path / "rec")
    with pytest.raises(DeviceError, match="already holds a recording"):
        FrameWriter(out)


def test_recording_camera_writes_every_captured_frame(twin, tmp_path):
    cam, sim = twin
    rec = RecordingCamera(cam, tmp_path / "run", camera_model="realsense_d455")
    rec.connect()
    captured = []
    for _ in range(3):
        captured.append(rec.capture())
        sim.advance(1.5)
    rec.close()
    assert rec.n_frames == 3 and rec.serial == "twin-7"
    got = list(read_recording(tmp_path / "run"))
    assert len(got) == 3
    for g, c in zip(got, captured):
        assert_same_frame(g, c)


def test_replay_serves_recording_with_its_stamps_then_is_exhausted(twin, system2, tmp_path):
    frames = twin_frames(twin, 3)
    out = write(frames, tmp_path / "rec")
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]  # the config's calibration, not the recorded pose
    cam = ReplayCamera(camera_spec_of(system2), T, {"path": str(out)})
    cam.connect()
    for f in frames:
        got = cam.capture()
        assert_same_frame(got, f)
        assert np.array_equal(got.T_base_cam, T)
    assert cam.serial == "twin-7"
    with pytest.raises(DeviceError, match="recording exhausted after 3 frames"):
        cam.capture()
    cam.close()


def test_replay_loop_starts_over(twin, system2, tmp_path):
    frames = twin_frames(twin, 2)
    out = write(frames, tmp_path / "rec")
    cam = ReplayCamera(camera_spec_of(system2), np.eye(4), {"path": str(out), "loop": True})
    cam.connect()
    stamps = [cam.capture().stamp_s for _ in range(5)]
    assert stamps == [0.0, 0.25, 0.0, 0.25, 0.0]
    cam.close()


def test_replay_needs_a_path_and_frames(system2, tmp_path):
    with pytest.raises(DeviceError, match="options.path"):
        ReplayCamera(camera_spec_of(system2), np.eye(4), {})
    FrameWriter(tmp_path / "empty").close()
    cam = ReplayCamera(camera_spec_of(system2), np.eye(4), {"path": str(tmp_path / "empty")})
    with pytest.raises(DeviceError, match="holds no frames"):
        cam.connect()
    assert not cam.is_connected


def test_cell_record_directory_from_the_twin_replays(tmp_path):
    cfg = load_system(CONFIGS / "system1.yaml")  # AiNSTEC: full 1624×1240 twin
    summary = record_frames(cfg, sim=True, frames=2, out=tmp_path / "ain", scenario=1, seed=0)
    assert summary["format"] == FORMAT and summary["frames"] == 2
    assert summary["depth_unit_m"] == 0.0001  # 0.1 mm covers the AiNSTEC's 1.6 m range
    assert summary["last_stamp_s"] > summary["first_stamp_s"]
    frames = list(read_recording(tmp_path / "ain"))
    assert [f.stamp_s for f in frames] == [summary["first_stamp_s"], summary["last_stamp_s"]]
    assert frames[0].intrinsics == camera_spec_of(cfg).intrinsics
    assert (frames[0].depth_m > 0).mean() > 0.5
    with pytest.raises(ValueError, match="RealSense"):
        record_frames(cfg, sim=True, frames=1, out=tmp_path / "x.db3", scenario=1, seed=0)
