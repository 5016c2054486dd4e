"""Find a sphere of known radius in a depth capture: the hand-eye calibration target.

Steps: back-project (paper "Data Collection", perception.deproject) only the pixel window
around where the sphere is expected, keep the points within `search_radius_m` of the
expected centre, find the sphere by RANSAC with the radius fixed (three surface points and
the radius give two centres; the camera sees the near side of the sphere, so the centre
is the one farther from the camera), then refine by least squares (Gauss–Newton on the
geometric distance ‖p − c‖ − r) on the inliers. The centre is fitted with the known
radius (a visible cap is at most a hemisphere: a free radius trades off against the
depth of the centre); a free-radius fit of the same inliers checks that what was found
really has that radius.

All points and centres are in the camera frame (`p_cam`), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.deproject import depth_to_points_cam
from perception.errors import PerceptionError, checked_points

RANSAC_HYPOTHESES = 400
RANSAC_SAMPLE_POINTS = 3000  # hypotheses are scored on at most this many points
_GN_ITERATIONS = 20
_GN_STEP_TOL_M = 1e-9
_MAD_TO_SIGMA = 1.4826  # σ of a Gaussian from its median absolute deviation


class SphereNotFound(PerceptionError):
    """No sphere of the expected radius near the expected place in this capture."""


@dataclass(frozen=True)
class SphereFit:
    centre_cam_m: np.ndarray  # (3,) fitted with the known radius
    radius_free_m: float  # radius of the free fit of the same inliers (the check)
    rms_m: float  # rms of ‖p − c‖ − r over the inliers
    n_points: int  # inliers used


def fit_sphere(points: np.ndarray, radius_m: float | None = None,
               centre0: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere through points (N, 3): (centre, radius, rms of the geometric
    residuals). With `radius_m` the radius is held fixed and only the centre is fitted.
    Starts from `centre0` or from the algebraic fit |p|² = 2 c·p + (r² − |c|²)."""
    p = checked_points(points, 3, "sphere points")
    if len(p) < 4:
        raise SphereNotFound(f"a sphere fit needs at least 4 points, got {len(p)}")
    if centre0 is None:
        A = np.column_stack([2.0 * p, np.ones(len(p))])
        sol, *_ = np.linalg.lstsq(A, np.einsum("ij,ij->i", p, p), rcond=None)
        c = sol[:3]
    else:
        c = np.asarray(centre0, dtype=float).copy()
    r = float(radius_m) if radius_m is not None else float(np.linalg.norm(p - c, axis=1).mean())
    for _ in range(_GN_ITERATIONS):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        dist[dist == 0.0] = 1e-12
        residual = dist - r
        J = -d / dist[:, None]  # ∂residual/∂c
        if radius_m is None:
            J = np.column_stack([J, -np.ones(len(p))])  # ∂residual/∂r
        step, *_ = np.linalg.lstsq(J, -residual, rcond=None)
        c = c + step[:3]
        if radius_m is None:
            r += float(step[3])
        if np.linalg.norm(step) < _GN_STEP_TOL_M:
            break
    rms = float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)))
    return c, r, rms


def _ransac_centre(p: np.ndarray, radius_m: float, tol_m: float,
                   rng: np.random.Generator) -> np.ndarray:
    """The fixed-radius centre with the most inliers over random point triples (vectorised)."""
    sample = p if len(p) <= RANSAC_SAMPLE_POINTS else p[rng.choice(len(p), RANSAC_SAMPLE_POINTS,
                                                                      replace=False)]
    a, b, c = (p[i] for i in rng.integers(0, len(p), (3, RANSAC_HYPOTHESES)))
    u, v = b - a, c - a
    n = np.cross(u, v)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-16
    nn = np.where(ok, nn, 1.0)
    # Circumcentre of the triangle a, b, c.
    cc = a + (np.einsum("ij,ij->i", u, u)[:, None] * np.cross(v, n)
              + np.einsum("ij,ij->i", v, v)[:, None] * np.cross(n, u)) / (2.0 * nn[:, None])
    h2 = radius_m**2 - np.einsum("ij,ij->i", cc - a, cc - a)
    ok &= h2 >= 0.0
    n_hat = n / np.sqrt(nn)[:, None]
    n_hat *= np.where(np.einsum("ij,ij->i", n_hat, cc) >= 0.0, 1.0, -1.0)[:, None]  # away from camera
    centres = (cc + np.sqrt(np.maximum(h2, 0.0))[:, None] * n_hat)[ok]
    if len(centres) == 0:
        raise SphereNotFound("no three points near the expected place lie on a sphere of "
                             f"radius {radius_m * 1e3:.1f} mm")
    dist = np.linalg.norm(sample[None, :, :] - centres[:, None, :], axis=2)
    counts = (np.abs(dist - radius_m) < tol_m).sum(axis=1)
    return centres[int(np.argmax(counts))]


def find_sphere(depth_m: np.ndarray, K: np.ndarray, radius_m: float, expected_cam_m: np.ndarray,
                *, search_radius_m: float = 0.08, inlier_tol_m: float = 0.003,
                min_points: int = 30, radius_tol_m: float = 0.003, seed: int = 0) -> SphereFit:
    """The sphere of `radius_m` whose centre lies within `search_radius_m` of
    `expected_cam_m` (camera frame), from a depth image (H×W metres, 0 = no return) and
    its 3×3 intrinsics K. Raises SphereNotFound with the reason: too few points there,
    no sphere of that radius among them, or a free-fit radius off by more than
    `radius_tol_m`."""
    expected = np.asarray(expected_cam_m, dtype=float).reshape(3)
    if not radius_m > 0 or not search_radius_m > radius_m:
        raise ValueError(f"need 0 < radius_m < search_radius_m, got {radius_m}, {search_radius_m}")
    depth = np.asarray(depth_m)
    K = np.asarray(K, dtype=float)
    if expected[2] <= search_radius_m:
        raise SphereNotFound(f"expected centre {np.round(expected, 3).tolist()} m is not in "
                             "front of the camera")
    # Pixel window holding the search ball (its nearest depth gives the widest image).
    z_near = expected[2] - search_radius_m
    u0 = K[0, 0] * expected[0] / expected[2] + K[0, 2]
    v0 = K[1, 1] * expected[1] / expected[2] + K[1, 2]
    du, dv = K[0, 0] * search_radius_m / z_near, K[1, 1] * search_radius_m / z_near
    h, w = depth.shape
    c0, c1 = max(0, int(np.floor(u0 - du))), min(w, int(np.ceil(u0 + du)) + 1)
    r0, r1 = max(0, int(np.floor(v0 - dv))), min(h, int(np.ceil(v0 + dv)) + 1)
    if c0 >= c1 or r0 >= r1:
        raise SphereNotFound(f"expected centre {np.round(expected, 3).tolist()} m projects "
                             f"outside the {w}×{h} image")
    K_roi = K.copy()
    K_roi[0, 2] -= c0
    K_roi[1, 2] -= r0
    p, _ = depth_to_points_cam(depth[r0:r1, c0:c1], K_roi)
    p = p[np.linalg.norm(p - expected, axis=1) < search_radius_m]
    if len(p) < min_points:
        raise SphereNotFound(f"only {len(p)} depth points within {search_radius_m * 1e3:.0f} mm "
                             f"of the expected centre (need {min_points}): target out of view, "
                             "occluded or too far from the expected place")
    centre = _ransac_centre(p, radius_m, inlier_tol_m, np.random.default_rng(seed))
    tol = inlier_tol_m
    for _ in range(3):  # refine, then re-select inliers with the noise seen
        inliers = p[np.abs(np.linalg.norm(p - centre, axis=1) - radius_m) < tol]
        if len(inliers) < min_points:
            raise SphereNotFound(f"only {len(inliers)} points lie on a sphere of radius "
                                 f"{radius_m * 1e3:.1f} mm (need {min_points})")
        centre, _, _ = fit_sphere(inliers, radius_m, centre)
        residual = np.linalg.norm(inliers - centre, axis=1) - radius_m
        sigma = _MAD_TO_SIGMA * float(np.median(np.abs(residual - np.median(residual))))
        tol = max(inlier_tol_m, 3.0 * sigma)
    inliers = p[np.abs(np.linalg.norm(p - centre, axis=1) - radius_m) < tol]
    centre, _, rms = fit_sphere(inliers, radius_m, centre)
    _, r_free, _ = fit_sphere(inliers, None, centre)
    if abs(r_free - radius_m) > radius_tol_m:
        raise SphereNotFound(f"the object found has radius {r_free * 1e3:.1f} mm, expected "
                             f"{radius_m * 1e3:.1f} ± {radius_tol_m * 1e3:.1f} mm: wrong target "
                             "diameter configured, or something else near the expected place")
    return SphereFit(centre, float(r_free), rms, len(inliers))
