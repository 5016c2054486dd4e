"""RealSense driver against librealsense itself: twin frames are written to a real `.db3`
by a software_device + rs.recorder, and the driver plays them back."""

import dataclasses

import numpy as np
import pyrealsense2 as rs
import pytest

from cell.config import load_system
from cell.record import record_frames
from cell.wiring import T_base_cam_of, camera_spec_of
from hal.base import CameraIntrinsics
from hal.cameras.realsense import RealSenseCamera, apply_preset, connected_serials, select_serial
from hal.cameras.replay import ReplayCamera
from hal.errors import DeviceError
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from simulators.realsense_recording import record_db3
from simulators.scenarios import make_world
from tests.conftest import CONFIGS

SMALL = CameraIntrinsics(160, 90, 81.0, 79.0, 78.5, 45.5)


@pytest.fixture(scope="module")
def system2():
    return load_system(CONFIGS / "system2.yaml")


@pytest.fixture(scope="module")
def twin_frames(system2):
    """Three frames of the D455 twin at 160×90, 0.5 s apart."""
    spec = dataclasses.replace(camera_spec_of(system2), intrinsics=SMALL)
    sim = SimContext(world=make_world(1, 0), speed_factor=float("inf"), seed=1)
    cam = SimCamera(spec, T_base_cam_of(system2), {"serial": "twin-455"}, sim)
    cam.connect()
    frames = []
    for _ in range(3):
        frames.append(cam.capture())
        sim.advance(0.5)
    return frames


def playback_camera(system2, path, **options):
    return RealSenseCamera(camera_spec_of(system2), T_base_cam_of(system2),
                           {"serial": "", "playback": str(path), **options}, None)


@pytest.mark.parametrize("unit", [0.001, 0.0001])
def test_twin_recording_plays_back_with_recorded_intrinsics_and_depth_scale(system2, twin_frames,
                                                                           tmp_path, unit):
    path = record_db3(twin_frames, tmp_path / "twin.db3", depth_unit_m=unit)
    cam = playback_camera(system2, path)
    cam.connect()
    # From the recording, not from the YAML (1280×720, fx 640): what the device reports.
    assert cam.intrinsics == SMALL
    assert cam.depth_scale_m == pytest.approx(unit, rel=1e-6)
    assert cam.serial == "twin-455"
    for want in twin_frames:
        got = cam.capture(timeout_s=5.0)
        assert (got.intrinsics.width_px, got.intrinsics.height_px) == (160, 90)
        assert (got.intrinsics.fx, got.intrinsics.fy, got.intrinsics.cx, got.intrinsics.cy) == \
            pytest.approx((81.0, 79.0, 78.5, 45.5))
        assert got.stamp_s == pytest.approx(want.stamp_s, abs=1e-6)
        assert np.array_equal(got.depth_m > 0, want.depth_m > 0)
        assert np.abs(got.depth_m - want.depth_m).max() <= unit  # within one depth unit
        assert np.array_equal(got.color, want.color)
        assert np.array_equal(got.T_base_cam, T_base_cam_of(system2))
    with pytest.raises(DeviceError, match="recording exhausted after 3 frames"):
        cam.capture(timeout_s=5.0)
    cam.close()


def test_unregistered_streams_are_aligned_to_colour(tmp_path):
    """A recording whose colour camera differs from its depth camera (as on a real D455)
    comes back on the colour pixel grid with the colour intrinsics."""
    path = tmp_path / "d455-like.db3"
    depth_k, color_k = rs.intrinsics(), rs.intrinsics()
    for k, f in ((depth_k, 50.0), (color_k, 40.0)):  # same image size, different focal length
        k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = 64, 48, f, f, 31.5, 23.5
        k.model, k.coeffs = rs.distortion.none, [0.0] * 5
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, "d455-like")
    sensors = []
    for name, stream, fmt, bpp, uid, k in [("Depth", rs.stream.depth, rs.format.z16, 2, 0, depth_k),
                                           ("Color", rs.stream.color, rs.format.rgb8, 3, 1, color_k)]:
        sensor = dev.add_sensor(name)
        vs = rs.video_stream()
        vs.type, vs.fmt, vs.bpp, vs.index, vs.uid, vs.fps = stream, fmt, bpp, 0, uid, 30
        vs.width, vs.height, vs.intrinsics = 64, 48, k
        sensors.append((sensor, sensor.add_video_stream(vs).as_video_stream_profile(), bpp))
    sensors[0][0].add_read_only_option(rs.option.depth_units, 0.001)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = np.eye(3).ravel().tolist(), [0.0, 0.0, 0.0]
    sensors[0][1].register_extrinsics_to(sensors[1][1], extrinsics)
    recorder = rs.recorder(str(path), dev)
    for sensor, profile, _ in sensors:
        sensor.open(profile)
        sensor.start(lambda f: None)
    for n in range(2):
        for (sensor, profile, bpp), pixels in zip(sensors, [np.full((48, 64), 1000, np.uint16),
                                                            np.full((48, 64, 3), 9, np.uint8)]):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, bpp * 64
            f.timestamp, f.frame_number, f.profile = 100.0 * (n + 1), n, profile
            f.domain = rs.timestamp_domain.hardware_clock
            sensor.on_video_frame(f)
    for sensor, _, _ in sensors:
        sensor.stop()
        sensor.close()
    del recorder

    cam = RealSenseCamera(camera_spec_of(load_system(CONFIGS / "system2.yaml")), np.eye(4),
                          {"playback": str(path)}, None)
    cam.connect()
    frame = cam.capture(timeout_s=5.0)
    assert frame.intrinsics == CameraIntrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)  # the colour's
    # a 1 m plane seen by a longer-focal depth camera covers only the centre of the colour image
    assert frame.depth_m[24, 32] == pytest.approx(1.0, abs=1e-3)
    assert frame.depth_m[0, 0] == 0.0 and frame.depth_m[47, 63] == 0.0
    assert frame.stamp_s == pytest.approx(0.1)
    cam.close()


def test_replay_camera_plays_a_db3(system2, twin_frames, tmp_path):
    path = record_db3(twin_frames, tmp_path / "twin.db3")
    cam = ReplayCamera(camera_spec_of(system2), np.eye(4), {"path": str(path), "loop": True})
    cam.connect()
    stamps = [cam.capture().stamp_s for _ in range(4)]
    assert stamps == pytest.approx([0.0, 0.5, 1.0, 0.0])
    cam.close()


def test_record_db3_needs_increasing_stamps(twin_frames, tmp_path):
    with pytest.raises(ValueError, match="does not follow"):
        record_db3([twin_frames[1], twin_frames[0]], tmp_path / "bad.db3")
    with pytest.raises(ValueError, match=r"\.db3"):
        record_db3(twin_frames, tmp_path / "bad.bag")


def test_serial_selection(system2, twin_frames, tmp_path):
    assert select_serial("", ["111", "222"]) == "111"
    assert select_serial("222", ["111", "222"]) == "222"
    with pytest.raises(DeviceError, match="serial '999' not found; connected: 111, 222"):
        select_serial("999", ["111", "222"])
    with pytest.raises(DeviceError, match="no RealSense device connected"):
        select_serial("", [])
    # This machine has no RealSense: a live driver says so, naming the requested serial.
    assert connected_serials() == []
    live = RealSenseCamera(camera_spec_of(system2), np.eye(4), {"serial": "123456"}, None)
    with pytest.raises(DeviceError, match=r"no RealSense device connected \(serial '123456' requested\)"):
        live.connect()
    # A playback answers for the serial that made it.
    path = record_db3(twin_frames, tmp_path / "twin.db3")
    with pytest.raises(DeviceError, match="made by RealSense serial 'twin-455', not the configured '123456'"):
        playback_camera(system2, path, serial="123456").connect()
    with pytest.raises(DeviceError, match="exclude each other"):
        playback_camera(system2, path, record_to=str(tmp_path / "again.db3"))


def test_cell_record_db3_from_the_d455_twin(system2, tmp_path):
    summary = record_frames(system2, sim=True, frames=2, out=tmp_path / "d455.db3", scenario=1, seed=0)
    assert summary["format"] == "realsense-db3" and summary["frames"] == 2
    cam = playback_camera(system2, tmp_path / "d455.db3")
    cam.connect()
    assert cam.intrinsics == camera_spec_of(system2).intrinsics
    frame = cam.capture(timeout_s=5.0)
    assert frame.stamp_s == pytest.approx(summary["first_stamp_s"], abs=1e-6)
    assert (frame.depth_m > 0).mean() > 0.5
    cam.close()


def test_visual_preset_needs_a_sensor_that_names_it():
    dev = rs.software_device()
    plain = dev.add_sensor("Depth")
    apply_preset(plain, "High Accuracy")  # no preset option: left alone
    assert not plain.supports(rs.option.visual_preset)
    unnamed = dev.add_sensor("Depth 2")
    unnamed.add_option(rs.option.visual_preset, rs.option_range(0, 5, 1, 1), True)
    with pytest.raises(DeviceError, match="'High Accuracy' unknown; this sensor has: no named presets"):
        apply_preset(unnamed, "High Accuracy")
