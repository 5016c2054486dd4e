"""Triangle-mesh geometry shared by the twins: closedness, volume, surface sampling,
mesh-mesh contact queries (distance, touching, interpenetration) and the xy footprint
clearance between objects.

Contact queries sample the surface of each mesh densely and query the other mesh with an
open3d RaycastingScene (exact point-to-triangle distance; inside/outside by ray parity,
so the meshes must be closed). Sampling is seeded from a constant, so every query is
reproducible. Open3d computes in float32: distances below ~1e-6 m are numerical zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull

from simulators.world import SimObject

SAMPLE_SPACING_M = 0.002  # surface sample spacing of contact queries
PENETRATION_TOL_M = 1e-5  # depths below this are float32 noise of faces lying on faces
_SAMPLING_SEED = 0  # constant: the same mesh always gets the same samples


@dataclass(frozen=True)
class TriMesh:
    """Vertices (V, 3) float64 metres and triangles (F, 3) int32, counter-clockwise seen
    from outside (outward normals)."""

    vertices: np.ndarray
    triangles: np.ndarray

    def transformed(self, T_new_old: np.ndarray) -> TriMesh:
        """This mesh (given in frame `old`) expressed in frame `new`."""
        v_new = self.vertices @ T_new_old[:3, :3].T + T_new_old[:3, 3]
        return TriMesh(v_new, self.triangles)


def as_mesh(item: SimObject | TriMesh) -> TriMesh:
    """A world object's mesh in the base frame (TriMesh is passed through)."""
    if isinstance(item, TriMesh):
        return item
    return TriMesh(item.vertices_base(), item.triangles)


def signed_volume(mesh: TriMesh) -> float:
    """Enclosed volume by the divergence theorem; negative when faces point inward."""
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def is_closed_and_oriented(mesh: TriMesh) -> bool:
    """Every directed edge occurs once and its reverse once: a closed, consistently
    oriented 2-manifold (what raycasting inside-tests need)."""
    t = mesh.triangles.astype(np.int64)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = int(t.max()) + 1
    keys = edges[:, 0] * n + edges[:, 1]
    reverse = edges[:, 1] * n + edges[:, 0]
    unique_keys = np.unique(keys)
    return len(unique_keys) == len(keys) and bool(np.isin(reverse, unique_keys).all())


def outward(mesh: TriMesh) -> TriMesh:
    """The mesh with its winding flipped if it encloses negative volume."""
    if signed_volume(mesh) >= 0.0:
        return mesh
    return TriMesh(mesh.vertices, np.ascontiguousarray(mesh.triangles[:, ::-1]))


def surface_samples(mesh: TriMesh, spacing_m: float = SAMPLE_SPACING_M) -> np.ndarray:
    """Vertices plus area-proportional random surface points (about one per spacing_m²)."""
    rng = np.random.default_rng(_SAMPLING_SEED)
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    counts = np.ceil(area / spacing_m**2).astype(np.int64)
    tri = np.repeat(np.arange(len(area)), counts)
    u, v = rng.random((2, len(tri)))
    flip = u + v > 1.0  # fold the unit square onto the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    return np.concatenate([mesh.vertices, pts])


def _scene(mesh: TriMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.triangles.astype(np.uint32)),
    )
    return scene


def _signed_distances(points: np.ndarray, mesh: TriMesh) -> np.ndarray:
    """Signed distance of points to a closed mesh, negative inside (nsamples=3: majority
    vote of three parity rays, robust to rays grazing an edge)."""
    q = o3d.core.Tensor(points.astype(np.float32))
    return _scene(mesh).compute_signed_distance(q, nsamples=3).numpy().astype(np.float64)


def _bounds_gap(a: TriMesh, b: TriMesh) -> float:
    """Separation of the axis-aligned bounding boxes (a lower bound of the surface
    distance); <= 0 when they overlap."""
    gap = np.maximum(a.vertices.min(0) - b.vertices.max(0), b.vertices.min(0) - a.vertices.max(0))
    return float(gap.max())


def interpenetration_depth(a: SimObject | TriMesh, b: SimObject | TriMesh) -> float:
    """How deep (m) the surface of either mesh reaches into the other; 0 when they are
    apart or only touch. Resolution is the sample spacing (~2 mm) for edge-edge crossings;
    vertices are always tested."""
    ma, mb = as_mesh(a), as_mesh(b)
    if _bounds_gap(ma, mb) > 0.0:
        return 0.0
    d_ab = _signed_distances(surface_samples(ma), mb)
    d_ba = _signed_distances(surface_samples(mb), ma)
    return float(max(0.0, -d_ab.min(), -d_ba.min()))


def surface_distance(a: SimObject | TriMesh, b: SimObject | TriMesh,
                     max_m: float = np.inf) -> float:
    """Smallest distance (m) between the two surfaces, 0 if they interpenetrate by more
    than PENETRATION_TOL_M. Returns early with a lower bound > max_m when the bounding
    boxes are already farther apart than max_m."""
    ma, mb = as_mesh(a), as_mesh(b)
    box_gap = _bounds_gap(ma, mb)
    if box_gap > max_m:
        return box_gap
    d_ab = _signed_distances(surface_samples(ma), mb)
    d_ba = _signed_distances(surface_samples(mb), ma)
    if min(d_ab.min(), d_ba.min()) < -PENETRATION_TOL_M:
        return 0.0
    return float(max(0.0, min(np.abs(d_ab).min(), np.abs(d_ba).min())))


def objects_touching(a: SimObject | TriMesh, b: SimObject | TriMesh, tol_m: float) -> bool:
    """True when the surfaces are within tol_m of each other (or interpenetrate)."""
    return surface_distance(a, b, max_m=tol_m) <= tol_m


def footprint_xy(item: SimObject | TriMesh) -> np.ndarray:
    """Convex hull (K, 2), counter-clockwise, of the mesh projected on the base xy plane."""
    xy = as_mesh(item).vertices[:, :2]
    return xy[ConvexHull(xy).vertices]


def _point_segment_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (P, S) from points p (P, 2) to the segments a[k]–b[k] (S, 2)."""
    ab = b - a
    t = np.einsum("psk,sk->ps", p[:, None, :] - a[None], ab) / np.einsum("sk,sk->s", ab, ab)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - closest, axis=2)


def convex_polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Distance between two convex counter-clockwise polygons; 0 when they overlap."""
    for poly in (P, Q):
        edge = np.roll(poly, -1, axis=0) - poly
        normal = np.column_stack([edge[:, 1], -edge[:, 0]])  # outward for counter-clockwise
        # separating axis: all of the other polygon lies outside one edge's line
        if np.any((np.einsum("ek,qk->eq", normal, Q if poly is P else P)
                   - np.einsum("ek,ek->e", normal, poly)[:, None]).min(axis=1) > 0.0):
            break
    else:
        return 0.0
    return float(min(_point_segment_distances(P, Q, np.roll(Q, -1, axis=0)).min(),
                     _point_segment_distances(Q, P, np.roll(P, -1, axis=0)).min()))


def footprint_clearance(a: SimObject | TriMesh, b: SimObject | TriMesh) -> float:
    """Distance (m) between the xy footprints (convex hulls of the projections on the base
    xy plane): the room a vertically descending finger has between the two objects. It is
    a lower bound of their 3-D distance; 0 when the footprints overlap."""
    return convex_polygon_distance(footprint_xy(a), footprint_xy(b))
