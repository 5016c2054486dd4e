"""Recorded camera frames on disk: the `cdrgp-frames-v1` directory format, and reading
any recording (such a directory, or a RealSense `.db3`) back as `hal.base.Frame`s.

Directory format `cdrgp-frames-v1` (one directory per recording):

    meta.json                  recording metadata, rewritten after every frame
    frame_000000_depth.png     16-bit greyscale PNG: depth / depth_unit_m, 0 = no return
    frame_000000_color.png     8-bit RGB PNG registered to the depth image (when has_color)
    frame_000001_depth.png     ...

`meta.json`:

    {"format": "cdrgp-frames-v1",
     "camera_model": "realsense_d455",          # the config's camera model ("" if unknown)
     "serial": "123456789012",
     "intrinsics": {"width_px": 1280, "height_px": 720,
                    "fx": 640.0, "fy": 640.0, "cx": 639.5, "cy": 359.5},
     "depth_unit_m": 0.001,                     # metres per depth-PNG count
     "has_color": true,
     "T_base_cam": [[...4x4...]],               # hand-eye pose at recording time (informational)
     "frames": [{"stamp_s": 0.0, "depth": "frame_000000_depth.png",
                 "color": "frame_000000_color.png"}, ...]}

Depth is stored as round(depth_m / depth_unit_m); depths that do not fit 16 bits, and
non-finite or non-positive ones, are stored as 0 (no return). All frames of a recording
share one camera and one set of intrinsics.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Generator

import numpy as np
from PIL import Image, UnidentifiedImageError

from hal.base import Camera, CameraIntrinsics, Frame
from hal.errors import DeviceError, ProtocolError

FORMAT = "cdrgp-frames-v1"
META_NAME = "meta.json"
Z16_MAX = np.iinfo(np.uint16).max


def depth_to_z16(depth_m: np.ndarray, depth_unit_m: float) -> np.ndarray:
    """H×W uint16 counts of depth_unit_m; 0 where there is no return or the depth does
    not fit 16 bits."""
    with np.errstate(invalid="ignore"):
        counts = np.round(np.asarray(depth_m, dtype=np.float64) / depth_unit_m)
        ok = np.isfinite(counts) & (counts > 0) & (counts <= Z16_MAX)
    return np.where(ok, counts, 0).astype(np.uint16)


def z16_to_depth(z16: np.ndarray, depth_unit_m: float) -> np.ndarray:
    return (z16.astype(np.float64) * depth_unit_m).astype(np.float32)


def _intrinsics_dict(k: CameraIntrinsics) -> dict:
    return {"width_px": k.width_px, "height_px": k.height_px, "fx": k.fx, "fy": k.fy,
            "cx": k.cx, "cy": k.cy}


class FrameWriter:
    """Writes frames into a new `cdrgp-frames-v1` directory (created if needed; one that
    already holds a recording is refused rather than overwritten)."""

    def __init__(self, out_dir: str | Path, depth_unit_m: float = 0.001, camera_model: str = ""):
        if not depth_unit_m > 0:
            raise ValueError(f"depth_unit_m must be positive, got {depth_unit_m}")
        self.out_dir = Path(out_dir)
        if (self.out_dir / META_NAME).exists():
            raise DeviceError(f"{self.out_dir / META_NAME} exists: {self.out_dir} already holds a "
                              f"recording; choose a new directory")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.depth_unit_m = float(depth_unit_m)
        self.camera_model = camera_model
        self._meta: dict | None = None

    @property
    def n_frames(self) -> int:
        return 0 if self._meta is None else len(self._meta["frames"])

    def write(self, frame: Frame) -> None:
        k = frame.intrinsics
        if frame.depth_m.shape != (k.height_px, k.width_px):
            raise ValueError(f"depth is {frame.depth_m.shape}, intrinsics say "
                             f"{(k.height_px, k.width_px)}")
        if self._meta is None:
            self._meta = {"format": FORMAT, "camera_model": self.camera_model,
                          "serial": frame.serial, "intrinsics": _intrinsics_dict(k),
                          "depth_unit_m": self.depth_unit_m, "has_color": frame.color is not None,
                          "T_base_cam": np.asarray(frame.T_base_cam, dtype=float).tolist(),
                          "frames": []}
        elif _intrinsics_dict(k) != self._meta["intrinsics"] or \
                (frame.color is not None) != self._meta["has_color"]:
            raise ValueError("all frames of a recording must share intrinsics and colour; "
                             f"frame {self.n_frames} differs from frame 0")
        stem = f"frame_{self.n_frames:06d}"
        entry = {"stamp_s": float(frame.stamp_s), "depth": f"{stem}_depth.png"}
        Image.fromarray(depth_to_z16(frame.depth_m, self.depth_unit_m)).save(
            self.out_dir / entry["depth"])
        if frame.color is not None:
            entry["color"] = f"{stem}_color.png"
            Image.fromarray(np.asarray(frame.color, dtype=np.uint8)).save(self.out_dir / entry["color"])
        self._meta["frames"].append(entry)
        self._write_meta()  # every frame: a crash mid-run still leaves a valid recording

    def _write_meta(self) -> None:
        tmp = self.out_dir / (META_NAME + ".tmp")
        tmp.write_text(json.dumps(self._meta, indent=1))
        os.replace(tmp, self.out_dir / META_NAME)

    def close(self) -> None:
        if self._meta is None:  # no frame: still a valid, empty recording
            self._meta = {"format": FORMAT, "camera_model": self.camera_model, "serial": "",
                          "intrinsics": None, "depth_unit_m": self.depth_unit_m,
                          "has_color": False, "T_base_cam": None, "frames": []}
            self._write_meta()

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class _Recording:
    """A parsed meta.json."""

    serial: str
    intrinsics: CameraIntrinsics | None  # None only for an empty recording
    depth_unit_m: float
    has_color: bool
    T_base_cam: np.ndarray | None
    frames: list[tuple[float, str, str | None]]  # (stamp_s, depth file, colour file)


def _load_meta(directory: Path) -> _Recording:
    path = directory / META_NAME
    if not path.is_file():
        raise DeviceError(f"{path} not found: {directory} is not a {FORMAT} recording")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ProtocolError(f"{path}: format is {found!r}, expected {FORMAT!r}")
    try:
        frames = [(float(f["stamp_s"]), str(f["depth"]), f.get("color")) for f in meta["frames"]]
        has_color = bool(meta["has_color"])
        if has_color and any(color is None for _, _, color in frames):
            raise ValueError("has_color is true but a frame lists no colour image")
        return _Recording(
            serial=str(meta["serial"]),
            intrinsics=CameraIntrinsics(**meta["intrinsics"]) if frames else None,
            depth_unit_m=float(meta["depth_unit_m"]), has_color=has_color,
            T_base_cam=np.asarray(meta["T_base_cam"], dtype=float).reshape(4, 4) if frames else None,
            frames=frames)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ProtocolError(f"{path}: malformed metadata ({type(exc).__name__}: {exc})") from None


def _read_png(path: Path, mode: str, shape: tuple[int, ...]) -> np.ndarray:
    if not path.is_file():
        raise DeviceError(f"{path} not found (listed in {path.parent / META_NAME})")
    try:
        with Image.open(path) as im:
            im.load()
            found_mode, data = im.mode, np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ProtocolError(f"{path}: not a readable PNG ({exc})") from None
    if found_mode != mode or data.shape != shape:
        raise ProtocolError(f"{path}: expected a {mode} image of shape {shape}, found "
                            f"{found_mode} of shape {data.shape}")
    return data


def _read_directory(directory: Path, T_base_cam: np.ndarray | None) -> Generator[Frame, None, None]:
    rec = _load_meta(directory)  # now, so a bad recording fails before the first frame
    return _directory_frames(directory, rec, T_base_cam)


def _directory_frames(directory: Path, rec: _Recording,
                      T_base_cam: np.ndarray | None) -> Generator[Frame, None, None]:
    k = rec.intrinsics
    T = rec.T_base_cam if T_base_cam is None else np.asarray(T_base_cam, dtype=float)
    hw = (k.height_px, k.width_px) if k is not None else (0, 0)
    for stamp_s, depth_name, color_name in rec.frames:
        z16 = _read_png(directory / depth_name, "I;16", hw)
        color = _read_png(directory / color_name, "RGB", hw + (3,)) if rec.has_color else None
        yield Frame(depth_m=z16_to_depth(z16, rec.depth_unit_m), intrinsics=k, T_base_cam=T.copy(),
                    stamp_s=stamp_s, serial=rec.serial, color=color)


def read_recording(path: str | Path,
                   T_base_cam: np.ndarray | None = None) -> Generator[Frame, None, None]:
    """Frames of a recording, in order: a `cdrgp-frames-v1` directory or a RealSense
    `.db3` file. Frames carry `T_base_cam` when given, else the recorded pose (identity
    for `.db3`, which has none). The metadata is checked at once; frames are read as the
    iterator advances (close() it to release a .db3 playback early)."""
    path = Path(path)
    if path.suffix == ".db3":
        from hal.cameras.realsense import read_db3  # pyrealsense2 only when needed

        return read_db3(path, T_base_cam)
    if path.is_dir():
        return _read_directory(path, T_base_cam)
    raise DeviceError(f"{path}: not a recording (expected a {FORMAT} directory holding "
                      f"{META_NAME}, or a RealSense .db3 file)")


class RecordingCamera(Camera):
    """Wraps any camera and writes every frame it captures to a `cdrgp-frames-v1`
    directory (e.g. a cycle-ordered recording of a `cell run`)."""

    def __init__(self, inner: Camera, out_dir: str | Path, depth_unit_m: float = 0.001,
                 camera_model: str = ""):
        super().__init__()
        self.inner = inner
        self._writer = FrameWriter(out_dir, depth_unit_m, camera_model)

    @property
    def serial(self) -> str:
        return self.inner.serial

    @property
    def n_frames(self) -> int:
        return self._writer.n_frames

    def _connect(self, timeout_s: float) -> None:
        self.inner.connect(timeout_s)

    def _close(self) -> None:
        try:
            self.inner.close()
        finally:
            self._writer.close()

    def capture(self, timeout_s: float = 2.0) -> Frame:
        self._require_connected()
        frame = self.inner.capture(timeout_s)
        self._writer.write(frame)
        return frame
