"""`cell record`: capture N frames from a system's camera (its twin with --sim, or the
real device) into a `cdrgp-frames-v1` directory (hal.cameras.recording) or, for a
RealSense model, a librealsense `.db3` (simulators.realsense_recording)."""

from __future__ import annotations

from pathlib import Path

from cell.config import SystemConfig
from cell.wiring import build_devices
from hal.cameras.recording import FORMAT, FrameWriter

SIM_FRAME_PERIOD_S = 1.0 / 30.0  # the twin's clock advances this between frames
DEPTH_UNITS_M = (0.0001, 0.001)  # the finest unit whose 16-bit range covers the camera's


def depth_unit_for(depth_max_m: float) -> float:
    return next((u for u in DEPTH_UNITS_M if 65535 * u >= depth_max_m), DEPTH_UNITS_M[-1])


def is_realsense(cfg: SystemConfig) -> bool:
    return cfg.camera.model.startswith("realsense") or cfg.system.camera.driver == "realsense"


def record_frames(cfg: SystemConfig, *, sim: bool, frames: int, out: Path, scenario: int,
                  seed: int) -> dict:
    """Record `frames` captures to `out` (a `.db3` path: RealSense recording; otherwise a
    directory) and return a summary of what was written."""
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    out = Path(out)
    db3 = out.suffix == ".db3"
    if db3 and not is_realsense(cfg):
        raise ValueError(f"{out}: .db3 recordings are for RealSense cameras; {cfg.camera.model} "
                         f"records to a directory (give --out without .db3)")
    depth_unit_m = 0.001 if db3 else depth_unit_for(cfg.camera.depth_range_m[1])
    devices = build_devices(cfg, sim=sim, scenario=scenario, seed=seed, speed_factor=float("inf"))
    camera = devices.camera

    def captures():
        for _ in range(frames):
            yield camera.capture(timeout_s=5.0)
            if devices.sim is not None:
                devices.sim.advance(SIM_FRAME_PERIOD_S)  # distinct stamps, as a device's

    camera.connect()
    stamps: list[float] = []
    try:
        if db3:
            from simulators.realsense_recording import record_db3  # pyrealsense2 only here

            def stamped():
                for frame in captures():
                    stamps.append(frame.stamp_s)
                    yield frame

            record_db3(stamped(), out, depth_unit_m)
        else:
            with FrameWriter(out, depth_unit_m, camera_model=cfg.camera.model) as writer:
                for frame in captures():
                    writer.write(frame)
                    stamps.append(frame.stamp_s)
        serial = camera.serial
    finally:
        camera.close()
    return {"out": str(out), "format": "realsense-db3" if db3 else FORMAT, "frames": len(stamps),
            "camera_model": cfg.camera.model, "serial": serial, "sim": sim,
            "scenario": scenario if sim else None, "seed": seed if sim else None,
            "depth_unit_m": depth_unit_m, "first_stamp_s": stamps[0], "last_stamp_s": stamps[-1]}
