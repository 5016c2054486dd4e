"""Twin frames → a real RealSense recording, written by librealsense itself.

A `rs.software_device` with a depth sensor (z16, read-only `depth_units` option) and,
when the frames have colour, a colour sensor (rgb8) is wrapped in `rs.recorder`; each
frame is pushed through `software_sensor.on_video_frame`. The streams carry the frames'
pinhole intrinsics (the twin's CameraSpec) and an identity depth→colour extrinsic (the
twin's colour is registered to its depth). librealsense 2.59 writes a rosbag2 `.db3`
file, complete once the recorder is destroyed. Playback pairs depth and colour by
timestamp, so stamps must increase strictly.
"""

from __future__ import annotations

import gc
import itertools
from pathlib import Path
from typing import Iterable

import numpy as np
import pyrealsense2 as rs

from hal.base import CameraIntrinsics, Frame
from hal.cameras.recording import depth_to_z16

DEVICE_NAME = "cdrgp camera twin"
_FPS = 30  # nominal: a recording's frames are read back by order, not by rate


def _rs_intrinsics(k: CameraIntrinsics) -> rs.intrinsics:
    out = rs.intrinsics()
    out.width, out.height = k.width_px, k.height_px
    out.fx, out.fy, out.ppx, out.ppy = k.fx, k.fy, k.cx, k.cy
    out.model = rs.distortion.none
    out.coeffs = [0.0] * 5
    return out


def _add_stream(sensor: rs.software_sensor, kind: rs.stream, fmt: rs.format, bpp: int,
                uid: int, k: CameraIntrinsics) -> rs.video_stream_profile:
    vs = rs.video_stream()
    vs.type, vs.fmt, vs.bpp, vs.index, vs.uid, vs.fps = kind, fmt, bpp, 0, uid, _FPS
    vs.width, vs.height = k.width_px, k.height_px
    vs.intrinsics = _rs_intrinsics(k)
    return sensor.add_video_stream(vs).as_video_stream_profile()


def _push(sensor: rs.software_sensor, profile: rs.video_stream_profile, pixels: np.ndarray,
          bpp: int, number: int, stamp_s: float, depth_unit_m: float | None = None) -> None:
    f = rs.software_video_frame()
    f.pixels = np.ascontiguousarray(pixels)  # pyrealsense2 copies the buffer
    f.bpp, f.stride = bpp, bpp * pixels.shape[1]
    f.timestamp, f.domain, f.frame_number = stamp_s * 1000.0, rs.timestamp_domain.hardware_clock, number
    f.profile = profile
    if depth_unit_m is not None:
        f.depth_units = depth_unit_m
    sensor.on_video_frame(f)


def record_db3(frames: Iterable[Frame], path: str | Path, depth_unit_m: float = 0.001) -> Path:
    """Write `frames` (same intrinsics and serial, strictly increasing stamps) to a
    RealSense `.db3` recording at `path`; returns the path."""
    path = Path(path)
    if path.suffix != ".db3":
        raise ValueError(f"{path}: a RealSense recording from librealsense 2.59 is a .db3 file")
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError("record_db3 needs at least one frame")
    k = first.intrinsics
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)

    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, DEVICE_NAME)
    dev.register_info(rs.camera_info.serial_number, first.serial)
    depth_sensor = dev.add_sensor("Depth")
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_unit_m)
    depth_profile = _add_stream(depth_sensor, rs.stream.depth, rs.format.z16, 2, 0, k)
    sensors = [(depth_sensor, depth_profile)]
    if first.color is not None:
        color_sensor = dev.add_sensor("Color")
        color_profile = _add_stream(color_sensor, rs.stream.color, rs.format.rgb8, 3, 1, k)
        extrinsics = rs.extrinsics()
        extrinsics.rotation, extrinsics.translation = np.eye(3).ravel().tolist(), [0.0, 0.0, 0.0]
        depth_profile.register_extrinsics_to(color_profile, extrinsics)
        sensors.append((color_sensor, color_profile))

    recorder = rs.recorder(str(path), dev)
    for sensor, profile in sensors:
        sensor.open(profile)
        sensor.start(lambda _frame: None)  # the recorder taps the stream; nothing else reads it
    try:
        last_stamp = -np.inf
        for n, frame in enumerate(itertools.chain([first], it)):
            if frame.intrinsics != k or frame.serial != first.serial or \
                    (frame.color is None) != (first.color is None):
                raise ValueError(f"frame {n} differs from frame 0 in intrinsics, serial or colour")
            if not frame.stamp_s > last_stamp:
                raise ValueError(f"frame {n}: stamp {frame.stamp_s} s does not follow "
                                 f"{last_stamp} s (librealsense pairs streams by timestamp)")
            last_stamp = frame.stamp_s
            _push(depth_sensor, depth_profile, depth_to_z16(frame.depth_m, depth_unit_m), 2, n,
                  frame.stamp_s, depth_unit_m)
            if frame.color is not None:
                _push(color_sensor, color_profile, np.asarray(frame.color, dtype=np.uint8), 3, n,
                      frame.stamp_s)
    finally:
        for sensor, _ in sensors:
            sensor.stop()
            sensor.close()
        del recorder
        gc.collect()  # the recorder finishes the file when it is destroyed
    return path
