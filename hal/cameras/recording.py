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

A hand-made folder (frames from elsewhere) needs only `format`, `intrinsics`,
`depth_unit_m` and `frames` with a `depth` (and `color`) file each: `serial`,
`camera_model`, `stamp_s` (0), `has_color` (every frame lists a colour image) and
`T_base_cam` (identity; `cell detect` and the replay camera pose frames by the system
file anyway) are optional. The intrinsics may use librealsense's names instead
(`width`, `height`, `ppx`, `ppy`, and `model` / `coeffs`, which must be zero: the
pinhole deprojection does not undistort). The file names are free; the images may be
other tools' 16-bit depth PNGs (e.g. millimetres: depth_unit_m 0.001).

Depth is stored as round(depth_m / depth_unit_m); depths that do not fit 16 bits, and
non-finite or non-positive ones, are stored as 0 (no return). All frames of a recording
share one camera and one set of intrinsics.

Reading checks every field of meta.json before any frame (exact JSON types, finite
numbers, a depth unit in [1 µm, 1 m], intrinsics with the principal point inside the
image, no unknown keys; ProtocolError naming the key) and that every frame file lies
inside the directory (no absolute path, no `..`, no symlink out); a PNG's size and mode
are checked from its header, before it is decoded.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Annotated, Generator, Literal

import numpy as np
from PIL import Image, UnidentifiedImageError
from pydantic import (AliasChoices, BaseModel, ConfigDict, Field, ValidationError,
                      field_validator, model_validator)

from hal.base import Camera, CameraIntrinsics, Frame
from hal.errors import DeviceError, ProtocolError

FORMAT = "cdrgp-frames-v1"
META_NAME = "meta.json"
Z16_MAX = np.iinfo(np.uint16).max
MAX_META_BYTES = 64 << 20  # ~80 bytes a frame: room for 800 000 frames
MAX_IMAGE_PX = 16384  # per side; larger than any depth camera's image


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


# meta.json is read with exact JSON types (strict: "true" is not a bool, "1280" not an
# int), every number finite (json reads NaN and Infinity), unknown keys refused.
_META = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)
_Px = Annotated[int, Field(ge=1, le=MAX_IMAGE_PX)]


def _plain_name(name: str) -> str:
    """A file name relative to the recording: no absolute path, no `..` (a recording must
    not make the reader open /etc/passwd or a neighbour's files), no backslash (`..\\`
    on Windows), no NUL (no file has one: the OS refuses such a path)."""
    path = PurePath(name)
    if not name or path.is_absolute() or ".." in path.parts or "\\" in name or "\0" in name:
        raise ValueError(f"a file name inside the recording, not {name!r}")
    return name


_FileName = Annotated[str, Field(max_length=255)]


class _FrameMeta(BaseModel):
    model_config = _META
    stamp_s: float = 0.0
    depth: _FileName
    color: _FileName | None = None

    @field_validator("depth", "color")
    @classmethod
    def _relative(cls, name: str | None) -> str | None:
        return name if name is None else _plain_name(name)


# librealsense's rs2_intrinsics names (width, height, ppx, ppy, model, coeffs), as
# `rs-enumerate-devices -c` and pyrealsense2 print them, are accepted beside ours.
_DISTORTION_MODELS = ("none", "brown_conrady", "modified_brown_conrady",
                      "inverse_brown_conrady", "kannala_brandt4", "ftheta")


class _IntrinsicsMeta(BaseModel):
    model_config = _META
    width_px: _Px = Field(validation_alias=AliasChoices("width_px", "width"))
    height_px: _Px = Field(validation_alias=AliasChoices("height_px", "height"))
    fx: Annotated[float, Field(gt=0)]
    fy: Annotated[float, Field(gt=0)]
    cx: float = Field(validation_alias=AliasChoices("cx", "ppx"))
    cy: float = Field(validation_alias=AliasChoices("cy", "ppy"))
    model: Literal[_DISTORTION_MODELS] = "none"
    coeffs: Annotated[list[float], Field(min_length=4, max_length=5)] = [0.0] * 5

    @field_validator("coeffs")
    @classmethod
    def _undistorted(cls, coeffs: list[float]) -> list[float]:
        # Deprojection is a plain pinhole: a distorted stream would put points off by
        # pixels at the image edges, so it is refused rather than silently misplaced.
        if any(c != 0.0 for c in coeffs):
            raise ValueError(f"lens distortion {coeffs} is not modelled: record the depth "
                             f"aligned to a stream with zero coeffs, or undistort the images")
        return coeffs

    @model_validator(mode="after")
    def _principal_point_inside(self):
        if not (0 <= self.cx <= self.width_px and 0 <= self.cy <= self.height_px):
            raise ValueError(f"principal point ({self.cx}, {self.cy}) outside the "
                             f"{self.width_px}×{self.height_px} image")
        return self


class _Meta(BaseModel):
    model_config = _META
    format: Literal[FORMAT]
    camera_model: Annotated[str, Field(max_length=256)] = ""
    serial: Annotated[str, Field(max_length=256)] = ""
    intrinsics: _IntrinsicsMeta | None
    # A count is at most a metre; a finer unit than 1 µm does not fit 16 bits usefully.
    depth_unit_m: Annotated[float, Field(ge=1e-6, le=1.0)]
    has_color: bool | None = None  # None: true when every frame lists a colour image
    T_base_cam: Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]],
                          Field(min_length=4, max_length=4)] | None = None
    frames: list[_FrameMeta]

    @model_validator(mode="after")
    def _frames_complete(self):
        if self.frames and self.intrinsics is None:
            raise ValueError("a recording with frames needs intrinsics")
        colours = [f.color is not None for f in self.frames]
        if self.has_color and not all(colours):
            raise ValueError("has_color is true but a frame lists no colour image")
        if self.has_color is None and any(colours) and not all(colours):
            raise ValueError(f"frames {[i for i, c in enumerate(colours) if not c][:5]} list "
                             f"no colour image but others do: all frames or none")
        return self


def _inside(directory: Path, name: str, meta_path: Path) -> str:
    """`name` if it resolves inside `directory` (a symlink pointing out is refused)."""
    root = directory.resolve()
    if not (root / name).resolve().is_relative_to(root):
        raise ProtocolError(f"{meta_path}: frame file {name!r} resolves outside {directory}")
    return name


def _load_meta(directory: Path) -> _Recording:
    path = directory / META_NAME
    if not path.is_file():
        raise DeviceError(f"{path} not found: {directory} is not a {FORMAT} recording")
    if path.stat().st_size > MAX_META_BYTES:
        raise ProtocolError(f"{path}: {path.stat().st_size} bytes, more than a recording's "
                            f"metadata ({MAX_META_BYTES})")
    try:
        meta = json.loads(path.read_text())
    except (ValueError, RecursionError) as exc:  # also too deep, or an int over 4300 digits
        raise ProtocolError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ProtocolError(f"{path}: format is {found!r}, expected {FORMAT!r}")
    try:
        m = _Meta.model_validate(meta)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(all)'}: {e['msg']}"
                             for e in exc.errors())
        raise ProtocolError(f"{path}: malformed metadata: {problems}") from None
    frames = [(f.stamp_s, _inside(directory, f.depth, path),
               None if f.color is None else _inside(directory, f.color, path)) for f in m.frames]
    return _Recording(
        serial=m.serial,
        intrinsics=CameraIntrinsics(**m.intrinsics.model_dump(exclude={"model", "coeffs"}))
        if frames else None,
        depth_unit_m=m.depth_unit_m,
        has_color=bool(frames) and all(c is not None for _, _, c in frames) if m.has_color is None
        else m.has_color,
        T_base_cam=None if m.T_base_cam is None else np.asarray(m.T_base_cam, dtype=float),
        frames=frames)


def _read_png(path: Path, mode: str, shape: tuple[int, ...]) -> np.ndarray:
    if not path.is_file():
        raise DeviceError(f"{path} not found (listed in {path.parent / META_NAME})")
    try:
        with Image.open(path) as im:
            # Mode and size come from the header: checked before decoding, so an image of
            # another size (a decompression bomb included) is never expanded.
            bands = len(im.getbands())
            found = (im.mode, (im.height, im.width) + ((bands,) if bands > 1 else ()))
            if found != (mode, shape):
                raise ProtocolError(f"{path}: expected a {mode} image of shape {shape}, "
                                    f"found {found[0]} of shape {found[1]}")
            im.load()
            return np.asarray(im)
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError,
            ValueError) as exc:
        raise ProtocolError(f"{path}: not a readable PNG ({exc})") from None


def _read_directory(directory: Path, T_base_cam: np.ndarray | None) -> Generator[Frame, None, None]:
    rec = _load_meta(directory)  # now, so a bad recording fails before the first frame
    return _directory_frames(directory, rec, T_base_cam)


def _directory_frames(directory: Path, rec: _Recording,
                      T_base_cam: np.ndarray | None) -> Generator[Frame, None, None]:
    k = rec.intrinsics
    T = np.asarray(T_base_cam if T_base_cam is not None else
                   rec.T_base_cam if rec.T_base_cam is not None else np.eye(4), dtype=float)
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
    for `.db3` and for a folder that records none). The metadata is checked at once; frames are read as the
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
