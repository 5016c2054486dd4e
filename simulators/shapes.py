"""Procedural, closed and outward-oriented triangle meshes of the graspable objects.

Every shape is given in its object frame: origin at the centre of its footprint, z up,
bottom at z = 0, so `T_base_obj` placing the origin on a surface makes the object rest on it.
Solids are built from two primitives that are closed by construction: revolving an (r, z)
profile about z (cylinders, cones, spheres, mugs, bottles, the doll, tori) and extruding a
simple polygon (blocks, prisms, arches, rounded boxes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from simulators.geometry import TriMesh, outward

_SEGMENTS = 40  # facets around a solid of revolution: < 0.4 % radius error


@dataclass(frozen=True)
class Shape:
    """A graspable object model. `support_half_extents_m` is the half size (object x, y)
    of a flat top face at z = height that can carry another object (None: cannot);
    `flat_bottom` says the object can stand on such a face."""

    kind: str
    mesh: TriMesh
    seen: bool = False
    slippery: bool = False
    support_half_extents_m: tuple[float, float] | None = None
    flat_bottom: bool = True

    @property
    def height_m(self) -> float:
        return float(self.mesh.vertices[:, 2].max())

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the smallest origin-centred circle holding the footprint."""
        return float(np.linalg.norm(self.mesh.vertices[:, :2], axis=1).max())


# ---------------------------------------------------------------- primitives
def lathe(profile_rz: np.ndarray, segments: int = _SEGMENTS, closed: bool = False,
          phase_rad: float = 0.0) -> TriMesh:
    """Revolve an (r, z) polyline about the z axis.

    Open profiles must start and end on the axis (r = 0); those end points become poles.
    A closed profile (`closed=True`, every r > 0) gives a torus-like solid."""
    prof = np.asarray(profile_rz, dtype=float)
    if closed and np.any(prof[:, 0] <= 0.0):
        raise ValueError("a closed lathe profile must stay off the axis (r > 0)")
    if not closed and (prof[0, 0] != 0.0 or prof[-1, 0] != 0.0 or np.any(prof[1:-1, 0] <= 0.0)):
        raise ValueError("an open lathe profile must start and end on the axis, r > 0 between")
    angles = phase_rad + 2.0 * np.pi * np.arange(segments) / segments
    cos, sin = np.cos(angles), np.sin(angles)
    verts: list[np.ndarray] = []
    rings: list[np.ndarray | int] = []  # per profile point: vertex indices of its ring, or pole
    for r, z in prof:
        start = sum(len(v) for v in verts)
        if r == 0.0:
            verts.append(np.array([[0.0, 0.0, z]]))
            rings.append(start)
        else:
            verts.append(np.column_stack([r * cos, r * sin, np.full(segments, z)]))
            rings.append(start + np.arange(segments))
    pairs = list(zip(rings[:-1], rings[1:]))
    if closed:
        pairs.append((rings[-1], rings[0]))
    tris = []
    for a, b in pairs:
        if isinstance(a, int):
            tris.append(np.column_stack([np.full(segments, a), np.roll(b, -1), b]))
        elif isinstance(b, int):
            tris.append(np.column_stack([a, np.roll(a, -1), np.full(segments, b)]))
        else:
            tris.append(np.column_stack([a, np.roll(a, -1), np.roll(b, -1)]))
            tris.append(np.column_stack([a, np.roll(b, -1), b]))
    return outward(TriMesh(np.concatenate(verts), np.concatenate(tris).astype(np.int32)))


def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _ear_clip(poly: np.ndarray) -> np.ndarray:
    """Triangulate a simple counter-clockwise polygon (indices into poly)."""
    idx = list(range(len(poly)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            p0, p1, p2 = poly[i0], poly[i1], poly[i2]
            if cross(p0, p1, p2) <= 1e-15:
                continue  # reflex or degenerate corner: not an ear
            others = [j for j in idx if j not in (i0, i1, i2)]
            if any(cross(p0, p1, poly[j]) >= 0 and cross(p1, p2, poly[j]) >= 0
                   and cross(p2, p0, poly[j]) >= 0 for j in others):
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            raise ValueError("polygon is not simple; cannot triangulate")
    tris.append(tuple(idx))
    return np.array(tris, dtype=np.int32)


def extrude(polygon_xy: np.ndarray, height_m: float) -> TriMesh:
    """Prism of a simple polygon in the xy plane, from z = 0 to z = height_m."""
    poly = np.asarray(polygon_xy, dtype=float)
    if _polygon_area(poly) < 0.0:
        poly = poly[::-1]
    n = len(poly)
    verts = np.vstack([np.column_stack([poly, np.zeros(n)]),
                       np.column_stack([poly, np.full(n, height_m)])])
    cap = _ear_clip(poly)
    i, j = np.arange(n), np.roll(np.arange(n), -1)
    sides = np.vstack([np.column_stack([i, j, j + n]), np.column_stack([i, j + n, i + n])])
    tris = np.vstack([cap[:, ::-1], cap + n, sides]).astype(np.int32)
    return outward(TriMesh(verts, tris))


def _side_extrusion(profile_xz: np.ndarray, depth_m: float) -> TriMesh:
    """Extrude a profile drawn in the object's xz plane (z up) along y, centred on y = 0."""
    m = extrude(profile_xz, depth_m)
    R_obj_ext = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, depth_m / 2], [0, 1.0, 0, 0], [0, 0, 0, 1]])
    return m.transformed(R_obj_ext)


def _lying(mesh_axis_z: TriMesh, radius_m: float) -> TriMesh:
    """Turn a solid of revolution (axis z, centred on z = 0) to lie along x on z = 0."""
    T = np.array([[0, 0, 1.0, 0], [0, 1.0, 0, 0], [-1.0, 0, 0, radius_m], [0, 0, 0, 1]])
    return mesh_axis_z.transformed(T)


def _rect(sx: float, sy: float) -> np.ndarray:
    return np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])


def _rounded_rect(sx: float, sy: float, r: float, n: int = 6) -> np.ndarray:
    pts = []
    for cx, cy, a0 in ((sx / 2 - r, sy / 2 - r, 0.0), (-sx / 2 + r, sy / 2 - r, np.pi / 2),
                       (-sx / 2 + r, -sy / 2 + r, np.pi), (sx / 2 - r, -sy / 2 + r, 1.5 * np.pi)):
        a = a0 + np.linspace(0.0, np.pi / 2, n)
        pts.append(np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]))
    return np.vstack(pts)


def _arc(cx: float, cz: float, r: float, a0: float, a1: float, n: int) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return np.column_stack([cx + r * np.cos(a), cz + r * np.sin(a)])


def _cup_profile(r_out: float, height: float, wall: float, floor: float) -> np.ndarray:
    """(r, z) of an open-topped cup: outer wall up, rim, inner wall down to the floor."""
    return np.array([[0, 0], [r_out, 0], [r_out, height], [r_out - wall, height],
                     [r_out - wall, floor], [0, floor]])


# ---------------------------------------------------------------- shape builders
def block(sx: float, sy: float, sz: float, kind: str, seen: bool = False) -> Shape:
    return Shape(kind, extrude(_rect(sx, sy), sz), seen=seen, support_half_extents_m=(sx / 2, sy / 2))


def cylinder(radius: float, height: float, kind: str = "cylinder") -> Shape:
    prof = [[0, 0], [radius, 0], [radius, height], [0, height]]
    h = radius / np.sqrt(2.0)  # inscribed square of the top disc
    return Shape(kind, lathe(prof), support_half_extents_m=(h, h))


def triangular_prism() -> Shape:
    tri = np.array([[-0.025, 0.0], [0.025, 0.0], [0.0, 0.035]])
    return Shape("triangular_prism", _side_extrusion(tri, 0.025))


def arch() -> Shape:
    """75 × 25 × 40 mm block with a half-cylinder (r 17.5 mm) cut from its underside."""
    w, h, r = 0.075, 0.04, 0.0175
    cut = _arc(0.0, 0.0, r, np.pi, 0.0, 17)  # (-r, 0) over the top to (r, 0)
    outline = np.vstack([[[-w / 2, 0.0]], cut, [[w / 2, 0.0], [w / 2, h], [-w / 2, h]]])
    return Shape("arch", _side_extrusion(outline, 0.025), support_half_extents_m=(w / 2, 0.0125))


def chamfered_cube() -> Shape:
    s, c = 0.04, 0.007
    a, b = s / 2, s / 2 - c  # half side, half length of a straight edge
    octagon = np.array([[-b, -a], [b, -a], [a, -b], [a, b], [b, a], [-b, a], [-a, b], [-a, -b]])
    return Shape("chamfered_cube", extrude(octagon, s), support_half_extents_m=(s / 2 - c, s / 2 - c))


def half_cylinder() -> Shape:
    """A half-round bar (r 25 mm, 50 mm long) lying on its flat face."""
    return Shape("half_cylinder", _side_extrusion(_arc(0.0, 0.0, 0.025, 0.0, np.pi, 20), 0.05))


def sphere(radius: float = 0.025, kind: str = "ball") -> Shape:
    prof = _arc(0.0, radius, radius, -np.pi / 2, np.pi / 2, 20)
    prof[[0, -1], 0] = 0.0
    return Shape(kind, lathe(prof), flat_bottom=False)


def cone() -> Shape:
    return Shape("cone", lathe([[0, 0], [0.03, 0], [0, 0.06]]))


def torus(major_r: float = 0.03, minor_r: float = 0.012, kind: str = "ring") -> Shape:
    prof = _arc(major_r, minor_r, minor_r, 0.0, 2 * np.pi, 21)[:-1]
    return Shape(kind, lathe(prof, closed=True), flat_bottom=False)


def capsule(radius: float = 0.016, length: float = 0.09) -> Shape:
    """A pill lying along x: cylinder with hemispherical ends, `length` end to end."""
    half = length / 2 - radius
    prof = np.vstack([_arc(0.0, -half, radius, -np.pi / 2, 0.0, 10),
                      _arc(0.0, half, radius, 0.0, np.pi / 2, 10)])
    prof[[0, -1], 0] = 0.0
    return Shape("capsule", _lying(lathe(prof), radius), flat_bottom=False)


def long_can() -> Shape:
    """A 200 mm spray can (50 mm diameter) lying on its side; smooth, so it slips."""
    r, half = 0.025, 0.10
    prof = [[0, -half], [r, -half], [r, half], [0, half]]
    return Shape("long_can", _lying(lathe(prof), r), slippery=True, flat_bottom=False)


def doll() -> Shape:
    """Toy doll: a standing capsule body merged with a spherical head through a neck."""
    r_body, z_shoulder, r_neck, r_head = 0.022, 0.045, 0.011, 0.019
    z_head = z_shoulder + r_body + r_head * 0.8  # head centre: head overlaps the shoulders
    z = np.linspace(0.0, z_head + r_head, 61)
    body = np.where(z <= z_shoulder, r_body,
                    np.sqrt(np.clip(r_body**2 - (z - z_shoulder) ** 2, 0.0, None)))
    head = np.sqrt(np.clip(r_head**2 - (z - z_head) ** 2, 0.0, None))
    neck = np.where((z >= z_shoulder) & (z <= z_head), r_neck, 0.0)
    r = np.maximum.reduce([body, head, neck])
    r[-1] = 0.0  # top of the head on the axis
    prof = np.vstack([[[0.0, 0.0]], np.column_stack([r, z])])
    return Shape("doll", lathe(prof))


def mug() -> Shape:
    return Shape("mug", lathe(_cup_profile(0.035, 0.09, 0.004, 0.006)))


def bottle() -> Shape:
    shoulder = _arc(0.013, 0.11, 0.017, 0.0, np.pi / 2, 8)  # (0.030, 0.11) round to (0.013, 0.127)
    prof = np.vstack([[[0, 0], [0.03, 0]], shoulder, [[0.013, 0.17], [0.0, 0.17]]])
    return Shape("bottle", lathe(prof))


def bowl() -> Shape:
    """Small bowl: flat foot, flaring curved wall, open top (80 mm across, 35 mm high)."""
    r_foot, r_rim, height, wall, floor = 0.025, 0.04, 0.035, 0.004, 0.004
    s = np.linspace(0.0, 1.0, 9)
    outer = np.column_stack([r_foot + (r_rim - r_foot) * np.sin(s * np.pi / 2),
                             height * (1 - np.cos(s * np.pi / 2))])
    inner = np.column_stack([r_foot - wall + (r_rim - r_foot) * np.sin(s * np.pi / 2),
                             floor + (height - floor) * (1 - np.cos(s * np.pi / 2))])[::-1]
    prof = np.vstack([[[0.0, 0.0]], outer, inner, [[0.0, floor]]])
    return Shape("bowl", lathe(prof))


def soap_bar() -> Shape:
    return Shape("soap_bar", extrude(_rounded_rect(0.08, 0.05, 0.012), 0.025),
                 support_half_extents_m=(0.028, 0.013))


def place_bin(half_size_m: float, height_m: float, wall_m: float) -> TriMesh:
    """Square open box (thin walls, floor) standing on z = 0: a 4-facet lathe of a cup."""
    r = half_size_m * np.sqrt(2.0)  # circumradius of the square
    prof = _cup_profile(r, height_m, wall_m * np.sqrt(2.0), wall_m)
    return lathe(prof, segments=4, phase_rad=np.pi / 4)


def box_mesh(sx: float, sy: float, sz: float) -> TriMesh:
    """Box centred on the origin in x, y, from z = 0 to z = sz."""
    return extrude(_rect(sx, sy), sz)


# Seen classes: the rectangular building blocks of the training set (x × y × z, mm).
SEEN_BLOCK_SIZES_M: dict[str, tuple[float, float, float]] = {
    "block_25x25x25": (0.025, 0.025, 0.025),
    "block_50x25x25": (0.050, 0.025, 0.025),
    "block_75x25x25": (0.075, 0.025, 0.025),
    "block_50x50x25": (0.050, 0.050, 0.025),
    "block_50x25x50": (0.050, 0.025, 0.050),
}

SHAPE_BUILDERS: dict[str, Callable[[], Shape]] = {
    **{k: (lambda k=k, s=s: block(*s, kind=k, seen=True)) for k, s in SEEN_BLOCK_SIZES_M.items()},
    # unseen building blocks
    "cylinder": lambda: cylinder(0.02, 0.04),
    "pillar": lambda: cylinder(0.015, 0.06, kind="pillar"),
    "triangular_prism": triangular_prism,
    "arch": arch,
    "chamfered_cube": chamfered_cube,
    "half_cylinder": half_cylinder,
    # toy-like and varied objects
    "ball": sphere,
    "cone": cone,
    "ring": torus,
    "capsule": capsule,
    "doll": doll,
    "long_can": long_can,
    # everyday-like objects
    "mug": mug,
    "bottle": bottle,
    "bowl": bowl,
    "soda_can": lambda: cylinder(0.033, 0.12, kind="soda_can"),
    "snack_box": lambda: block(0.10, 0.06, 0.035, kind="snack_box"),
    "soap_bar": soap_bar,
}


def make_shape(kind: str) -> Shape:
    """The shape of `kind`: one of SHAPE_BUILDERS or a library kind (simulators/library.py)."""
    from simulators.library import LIBRARY_PREFIX, library_shape  # it builds on this module

    if kind.startswith(LIBRARY_PREFIX):
        return library_shape(kind)
    try:
        return SHAPE_BUILDERS[kind]()
    except KeyError:
        raise KeyError(f"unknown object kind {kind!r}; known: {', '.join(SHAPE_BUILDERS)}") from None
