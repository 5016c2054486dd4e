"""`cell calibrate-table`: a camera pose from one frame's table plane, for a camera with no
robot (someone else's recording, a camera not yet mounted on a cell), so that `cell
detect` and the evaluations can run on its frames.

The new system file is the template's with `camera.T_base_cam` (and, with a polygon,
`pick_area`) replaced. The base frame it defines follows these rules:

    z        the table's normal, towards the camera; the table top is at z = --table-z (0)
    origin   the table point seen at the anchor pixel (--anchor-px; default the polygon's
             centroid, else the principal point) lands at the centre (x, y) of the
             template's pick area, so its pick area, bin and reach stay meaningful
    x        turned about z so that the camera looks across the table in the same base
             direction as the template's camera does, plus --yaw-deg

The table is the largest plane (open3d RANSAC, then a least-squares refit on its
inliers) among the points inside the polygon (--polygon, pixels), else inside the middle
half of the image in each direction. With --polygon, the pick area becomes the polygon's
corners on the table, as an axis-aligned box from 1 cm below the table to the template's
pick-area height above it (the workspace grows to hold it if needed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from cell.calibrate import CalibrationError, write_calibrated
from cell.config import SystemConfig
from hal.base import Frame
from hal.cameras.recording import read_recording
from perception.deproject import depth_to_points_cam

MIN_REGION_POINTS = 500
MIN_INLIER_SHARE = 0.3  # of the region's points: less is no table, but clutter or a wall
RANSAC_ITERATIONS = 2000
PICK_BELOW_TABLE_M = 0.01


@dataclass(frozen=True)
class CameraPlane:
    """A plane {p : normal · p = offset_m} in the camera frame, normal towards the camera
    (so the camera, at the origin, is −offset_m above it)."""

    normal: np.ndarray
    offset_m: float
    inlier_share: float
    rms_m: float

    def ray_point(self, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Where the rays through pixels uv (N, 2) meet the plane, camera frame (N, 3)."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        rays = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                                np.ones(len(uv))])
        along = rays @ self.normal
        with np.errstate(divide="ignore"):
            t = self.offset_m / along
        if np.any(~np.isfinite(t) | (t <= 0)):
            raise CalibrationError(f"pixel(s) {uv[~np.isfinite(t) | (t <= 0)].tolist()} look "
                                   f"above the horizon of the table plane: choose points on the table")
        return rays * t[:, None]


def region_mask(shape: tuple[int, int], polygon_px: np.ndarray | None) -> np.ndarray:
    """H×W bool: inside the polygon, or the middle half of the image in each direction."""
    h, w = shape
    if polygon_px is None:
        mask = np.zeros(shape, dtype=bool)
        mask[h // 4:h - h // 4, w // 4:w - w // 4] = True
        return mask
    im = Image.new("1", (w, h), 0)
    ImageDraw.Draw(im).polygon([tuple(p) for p in polygon_px], fill=1)
    return np.asarray(im, dtype=bool)


def fit_camera_plane(p_cam: np.ndarray, distance_m: float, seed: int = 0) -> CameraPlane:
    """The largest plane among `p_cam` (camera frame), refitted on its inliers."""
    import open3d as o3d

    if len(p_cam) < MIN_REGION_POINTS:
        raise CalibrationError(f"only {len(p_cam)} points with depth in the region (need "
                               f"{MIN_REGION_POINTS}): give a --polygon on the table")
    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_cam))
    _, inliers = pcd.segment_plane(distance_m, 3, RANSAC_ITERATIONS)
    q = p_cam[np.asarray(inliers)]
    centre = q.mean(axis=0)
    normal = np.linalg.eigh((q - centre).T @ (q - centre))[1][:, 0]
    if normal @ centre > 0:  # the camera (the origin) on the positive side
        normal = -normal
    offset = float(normal @ centre)
    d = p_cam @ normal - offset
    inside = np.abs(d) < distance_m
    share = float(inside.mean())
    if share < MIN_INLIER_SHARE:
        raise CalibrationError(f"the largest plane holds only {share:.0%} of the region's points "
                               f"(need {MIN_INLIER_SHARE:.0%}): give a --polygon on the table")
    return CameraPlane(normal, offset, share, float(np.sqrt(np.mean(d[inside] ** 2))))


def _heading(axis_base: np.ndarray, down_fallback: np.ndarray) -> float:
    """Base-frame heading of a camera axis projected on the table (its image-up axis when
    it looks straight down)."""
    a = axis_base if math.hypot(axis_base[0], axis_base[1]) > 1e-3 else down_fallback
    return math.atan2(a[1], a[0])


def pose_from_plane(plane: CameraPlane, anchor_cam: np.ndarray, template_T_base_cam: np.ndarray,
                    anchor_base_xy: np.ndarray, table_z_m: float, yaw_rad: float) -> np.ndarray:
    """T_base_cam by the module's rules."""
    n = plane.normal
    fwd = np.array([0.0, 0.0, 1.0]) - n[2] * n  # the optical axis on the table
    if np.linalg.norm(fwd) < 1e-3:  # looking straight down: image-up instead
        fwd = np.array([0.0, -1.0, 0.0]) - (-n[1]) * n
    fwd /= np.linalg.norm(fwd)
    R_t = template_T_base_cam[:3, :3]
    psi = _heading(R_t[:, 2], -R_t[:, 1]) + yaw_rad
    left = np.cross(n, fwd)
    x_b = math.cos(psi) * fwd - math.sin(psi) * left
    y_b = math.cos(psi) * left + math.sin(psi) * fwd
    R_base_cam = np.column_stack([x_b, y_b, n]).T
    T = np.eye(4)
    T[:3, :3] = R_base_cam
    T[:3, 3] = np.array([anchor_base_xy[0], anchor_base_xy[1], table_z_m]) - R_base_cam @ anchor_cam
    return T


def _frame_at(path: Path, index: int) -> Frame:
    frames = read_recording(path)
    try:
        for i, frame in enumerate(frames):
            if i == index:
                return frame
    finally:
        frames.close()
    raise ValueError(f"{path} has no frame {index}")


def parse_polygon(corners: list[str] | None) -> np.ndarray | None:
    """`U,V` corners (pixels) as (N, 2); ValueError unless 3 or more, each two numbers."""
    if not corners:
        return None
    try:
        poly = np.array([[float(c) for c in corner.split(",")] for corner in corners])
    except ValueError:
        raise ValueError(f"--polygon takes U,V pixel corners, got {' '.join(corners)!r}") from None
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.all(np.isfinite(poly)):
        raise ValueError(f"--polygon needs at least 3 U,V corners, got {' '.join(corners)!r}")
    return poly


def calibrate_table(cfg: SystemConfig, args) -> dict:
    from cell.wiring import T_base_cam_of, pick_area_of, workspace_of

    polygon = parse_polygon(args.polygon)
    frame = _frame_at(Path(args.frames), args.index)
    K, h_w = frame.K, frame.depth_m.shape
    if polygon is not None and (np.any(polygon < 0) or np.any(polygon[:, 0] > h_w[1])
                                or np.any(polygon[:, 1] > h_w[0])):
        raise ValueError(f"--polygon corners must lie in the {h_w[1]}×{h_w[0]} image")
    p_cam, pixel_index = depth_to_points_cam(frame.depth_m, K)
    in_region = region_mask(h_w, polygon).reshape(-1)[pixel_index]
    plane = fit_camera_plane(p_cam[in_region], args.plane_distance_mm * 1e-3)
    anchor_px = (np.asarray(args.anchor_px, dtype=float) if args.anchor_px is not None else
                 polygon.mean(axis=0) if polygon is not None else K[:2, 2])
    anchor_cam = plane.ray_point(K, anchor_px)[0]
    area = pick_area_of(cfg)
    centre_xy = 0.5 * (area.min_m[:2] + area.max_m[:2])
    T = pose_from_plane(plane, anchor_cam, T_base_cam_of(cfg), centre_xy, args.table_z,
                        math.radians(args.yaw_deg))
    boxes = None
    if polygon is not None:
        corners = plane.ray_point(K, polygon) @ T[:3, :3].T + T[:3, 3]
        lo = np.array([*corners[:, :2].min(axis=0), args.table_z - PICK_BELOW_TABLE_M])
        hi = np.array([*corners[:, :2].max(axis=0), args.table_z + area.max_m[2] - area.min_m[2]
                       - PICK_BELOW_TABLE_M])
        ws = workspace_of(cfg)
        boxes = {"pick_area": (lo, hi),
                 "workspace": (np.minimum(ws.min_m, lo), np.maximum(ws.max_m, hi))}
    tilt = math.degrees(math.acos(min(1.0, abs(plane.normal[2]))))
    comment = [f"From the table plane of frame {args.index} of {args.frames} "
               f"(cell calibrate-table): {plane.inlier_share:.0%} of the region on the plane, "
               f"RMS {plane.rms_m * 1e3:.1f} mm; camera {-plane.offset_m:.3f} m above it."]
    write_calibrated(cfg, Path(args.out), T, comment, args.force, boxes=boxes)
    return {"out": args.out, "frame": args.index, "inlier_share": round(plane.inlier_share, 3),
            "plane_rms_mm": round(plane.rms_m * 1e3, 2),
            "camera_height_m": round(-plane.offset_m, 4),
            "optical_axis_to_normal_deg": round(tilt, 1),
            "anchor_px": np.round(anchor_px, 1).tolist(),
            "T_base_cam": np.round(T, 6).tolist(),
            "pick_area": None if boxes is None else [np.round(b, 4).tolist() for b in boxes["pick_area"]]}


def add_parser(subparsers) -> argparse.ArgumentParser:
    c = subparsers.add_parser("calibrate-table", help="camera pose from one frame's table plane "
                              "(a camera with no robot); writes a system file")
    c.add_argument("--config", required=True, help="template system file (pick area, perception, "
                   "gripper, robot)")
    c.add_argument("--frames", required=True, metavar="DIR|X.db3", help="a recording")
    c.add_argument("--index", type=int, default=0, help="which frame (from 0)")
    c.add_argument("--polygon", nargs="+", metavar="U,V", help="the pick area's corners in "
                   "image pixels (3 or more): the plane is fitted inside it, and it becomes the "
                   "pick area")
    c.add_argument("--anchor-px", type=float, nargs=2, metavar=("U", "V"), help="the pixel whose "
                   "table point lands at the template pick area's centre (default: the "
                   "polygon's centroid, else the principal point)")
    c.add_argument("--yaw-deg", type=float, default=0.0, help="turn the base frame about the "
                   "table normal (default: the template camera's heading)")
    c.add_argument("--table-z", type=float, default=0.0, help="height of the table top, m")
    c.add_argument("--plane-distance-mm", type=float, default=8.0,
                   help="RANSAC inlier distance (real depth noise at 1 m is a few mm)")
    c.add_argument("--out", required=True, help="the new system file (never the template)")
    c.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_calibrate_table)
    return c


def cmd_calibrate_table(args) -> int:
    from cell.cli import EXIT_CONFIG, EXIT_FAILED, EXIT_OK, _load_to_start
    from hal.errors import DeviceError
    from perception.errors import PerceptionError

    cfg = _load_to_start(args.config)
    if cfg is None:
        return EXIT_CONFIG
    if args.index < 0 or not args.plane_distance_mm > 0:
        print("cell calibrate-table: --index must be >= 0 and --plane-distance-mm > 0",
              file=sys.stderr)
        return EXIT_CONFIG
    try:
        result = calibrate_table(cfg, args)
    except (CalibrationError, DeviceError, PerceptionError, ValueError) as exc:
        print(f"cell calibrate-table: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps(result))
    else:
        print(f"calibrate-table: wrote {result['out']}: camera {result['camera_height_m']} m above "
              f"the table, optical axis {result['optical_axis_to_normal_deg']}° from its normal, "
              f"{result['inlier_share']:.0%} of the region on the plane (RMS "
              f"{result['plane_rms_mm']} mm)")
    return EXIT_OK
