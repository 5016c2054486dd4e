"""Paper "Data Collection" and eq. 3: depth image → camera-frame points → robot base frame."""

from __future__ import annotations

import numpy as np

from perception.errors import InvalidInput
from perception.types import PointCloud

# A true pixel has at least this many 8-neighbours on its own surface (veil_pixels).
VEIL_MIN_SUPPORT = 3


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInput(f"K must be a finite 3×3 pinhole matrix with fx, fy > 0, got {K!r}")
    return K


def depth_to_points_cam(depth_m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image through the pinhole model (paper: "Data Collection").

    Pixel (u, v) with depth z becomes p_cam = (z (u − cx) / fx, z (v − cy) / fy, z).
    Pixels with depth 0 or non-finite depth carry no return and are skipped; negative
    depth is a driver bug and raises InvalidInput.

    Returns `p_cam` (N, 3) float64 and `pixel_index` (N,) int64, the row-major flat index
    v * W + u of each point's pixel (so colour or masks can be looked up later)."""
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or depth.size == 0:
        raise InvalidInput(f"depth must be a non-empty H×W image, got shape {depth.shape}")
    K = _check_intrinsics(K)
    flat = depth.reshape(-1)
    # `flat > 0` is False for NaN, so one comparison drops holes and NaNs alike.
    with np.errstate(invalid="ignore"):
        valid = flat > 0
        if np.any(flat < 0):
            raise InvalidInput("depth image holds negative values")
    valid &= np.isfinite(flat)
    pixel_index = np.flatnonzero(valid)
    z = flat[pixel_index].astype(np.float64)
    v, u = np.divmod(pixel_index, depth.shape[1])
    p_cam = np.empty((len(z), 3))
    p_cam[:, 0] = (u - K[0, 2]) * z / K[0, 0]
    p_cam[:, 1] = (v - K[1, 2]) * z / K[1, 1]
    p_cam[:, 2] = z
    return p_cam, pixel_index


def veil_pixels(depth_m: np.ndarray, K: np.ndarray, min_angle_rad: float,
                min_jump_m: float) -> np.ndarray:
    """H×W mask of the pixels on a veil: mixed depths along a depth edge, between the near
    and the far side, which stereo cameras return and which join an object to what lies
    behind it (the issue's "streak of mixed-depth pixels under the box's edge").

    A neighbour (8-neighbourhood) continues a pixel's surface when their depths differ by
    at most the step of a surface `min_angle_rad` off the viewing ray — a pixel's footprint
    at that depth (z / f, √2 of it to a diagonal neighbour) over tan(min_angle_rad) — or by
    at most `min_jump_m` (sensor noise on far, finely sampled surfaces). A pixel that fewer
    than VEIL_MIN_SUPPORT neighbours continue is on a veil: a mixed pixel hangs between the
    two sides, continued at most by the pixels of the veil beside it along the edge (two),
    while a true pixel has at least three on its own surface: five at the last pixel of a
    straight edge, three at a convex corner. A lone return amid holes goes with it. The
    ray is taken along the optical axis (off it the test is a little laxer, by the ray's
    obliquity: under 15 % within 30° of the axis).

    It replaced a rule that marked a pixel only with steep steps to both of its row's or
    its column's neighbours (PCL's ShadowPoints), which needs both neighbours' returns:
    a stereo camera's veils have holes beside them (edge dropouts, shadows), and on a full
    D455 twin frame that rule dropped 18 % of the pixels more than 4 mm off their
    surface, this one 59 %. Measured on the D455 twin, realism `sensor`,
    scenarios 2, 5, 6, seeds 300000–300009 (`cdrgp`, boxes model, colour cue off): mean
    AP50 61.3 without a filter, 62.7 with the old rule at 10°, 74.9 with this one at 10°
    and 81.2 at 20°; taking out exactly the twin's mixed pixels gives 81.1."""
    z = np.asarray(depth_m, dtype=np.float32)
    K = _check_intrinsics(K)
    # |z_b − z_a| ≤ (z_a + z_b) / 2 · k (· √2 diagonally), or ≤ min_jump_m; a pair is
    # tested once and counts for both of its pixels.
    k = np.float32(0.5 / (min(K[0, 0], K[1, 1]) * np.tan(min_angle_rad)))
    floor = np.float32(min_jump_m)
    h, w = z.shape
    support = np.zeros(z.shape, dtype=np.uint8)
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):  # pixel a and its neighbour b = a + (dv, du)
        at_a = (slice(0, h - dv), slice(max(0, -du), w - max(0, du)))
        at_b = (slice(dv, h), slice(max(0, du), w - max(0, -du)))
        a, b = z[at_a], z[at_b]
        kk = k * np.float32(np.sqrt(2.0)) if dv and du else k
        ok = (np.abs(b - a) <= np.maximum((a + b) * kk, floor)) & (a > 0) & (b > 0)
        support[at_a] += ok
        support[at_b] += ok
    return (z > 0) & (support < VEIL_MIN_SUPPORT)


def drop_veils(depth_m: np.ndarray, K: np.ndarray, veil_angle_deg: float,
               veil_min_jump_m: float) -> np.ndarray:
    """`depth_m` with the veil pixels (veil_pixels) set to 0, no return; unchanged when
    veil_angle_deg is 0 (PerceptionParams.veil_angle_deg: off)."""
    if veil_angle_deg <= 0:
        return depth_m
    return np.where(veil_pixels(depth_m, K, np.radians(veil_angle_deg), veil_min_jump_m),
                    0.0, depth_m)


def camera_to_base(p_cam: np.ndarray, R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Paper eq. 3 for column vectors: p_base = R p_cam + T.

    The paper writes points as rows, `Cr = C · R + T`; for row vectors that matrix is Rᵀ of
    the column-vector hand-eye rotation used here (T_base_cam = [R T; 0 1]). Works on
    points or on instance centres alike, shape (N, 3) → (N, 3)."""
    p_cam = np.asarray(p_cam, dtype=float)
    R = np.asarray(R, dtype=float)
    T = np.asarray(T, dtype=float).reshape(-1)
    if p_cam.ndim != 2 or p_cam.shape[1] != 3:
        raise InvalidInput(f"points must be (N, 3), got shape {p_cam.shape}")
    if R.shape != (3, 3) or T.shape != (3,):
        raise InvalidInput(f"R must be 3×3 and T (3,), got {R.shape} and {T.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(T))):
        raise InvalidInput("hand-eye calibration holds NaN/inf")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InvalidInput(f"R is not a rotation matrix: {R.tolist()}")
    # Elementwise on purpose: a (N,3)@(3,3) matmul goes to multithreaded BLAS, which on a
    # busy 2-core machine was up to 20x slower than this for 2 M points.
    return p_cam[:, 0:1] * R[:, 0] + p_cam[:, 1:2] * R[:, 1] + p_cam[:, 2:3] * R[:, 2] + T


def check_frame(depth_m: np.ndarray, T_base_cam: np.ndarray, color: np.ndarray | None = None,
                size_px: tuple[int, int] | None = None) -> None:
    """Refuse a frame perception must not use (InvalidInput naming what is wrong):
    depth a non-empty H×W float image, finite (drivers store "no return" as 0, so NaN or
    inf is a driver fault; depth_to_points_cam refuses negative depth); of the
    (width, height) `size_px` its
    intrinsics describe, when given (deprojected with another image's intrinsics, every
    point lands in the wrong place); colour, when given, H×W×3 uint8 of the same size;
    T_base_cam a finite 4×4 rigid transform (rotation checked by camera_to_base)."""
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or depth.size == 0 or not np.issubdtype(depth.dtype, np.floating):
        raise InvalidInput(f"depth must be a non-empty H×W float image (metres), got "
                           f"{depth.dtype} of shape {depth.shape}")
    if size_px is not None and depth.shape != (size_px[1], size_px[0]):
        raise InvalidInput(f"depth is {depth.shape[1]}×{depth.shape[0]} px but its intrinsics "
                           f"describe a {size_px[0]}×{size_px[1]} image")
    if not np.isfinite(depth).all():
        raise InvalidInput("depth holds NaN/inf (no return must be 0)")
    if color is not None:
        color = np.asarray(color)
        if color.shape != (*depth.shape, 3) or color.dtype != np.uint8:
            raise InvalidInput(f"colour must be H×W×3 uint8 like depth {depth.shape}, got "
                               f"{color.dtype} of shape {color.shape}")
    T = np.asarray(T_base_cam, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.array_equal(T[3], [0, 0, 0, 1]):
        raise InvalidInput(f"T_base_cam must be a finite 4×4 rigid transform (last row "
                           f"0 0 0 1), got {T.tolist() if T.size <= 16 else T.shape}")


def frame_to_cloud(depth_m: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray,
                   color: np.ndarray | None = None,
                   size_px: tuple[int, int] | None = None,
                   veil_angle_deg: float = 0.0, veil_min_jump_m: float = 0.0) -> PointCloud:
    """Depth (+ registered colour) image → base-frame PointCloud (paper "Data Collection",
    eq. 3). `T_base_cam` is the 4×4 hand-eye calibration; rgb is kept when `color`
    (H×W×3 uint8, same size as depth) is given; `size_px` is the (width, height) of the
    image `K` belongs to (a camera frame's intrinsics). The frame is checked first
    (check_frame). With `veil_angle_deg` > 0 the pixels of veils (veil_pixels) carry no
    point."""
    check_frame(depth_m, T_base_cam, color, size_px)
    T_base_cam = np.asarray(T_base_cam, dtype=float)
    p_cam, pixel_index = depth_to_points_cam(
        drop_veils(depth_m, K, veil_angle_deg, veil_min_jump_m), K)
    p_base = camera_to_base(p_cam, T_base_cam[:3, :3], T_base_cam[:3, 3])
    rgb = None if color is None else np.asarray(color).reshape(-1, 3)[pixel_index]
    return PointCloud(p_base=p_base, rgb=rgb, pixel_index=pixel_index)
