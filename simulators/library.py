"""The wide object library of realism `library`: pybullet's 1,000 procedural objects
(pybullet_data/random_urdfs, `pip install pybullet`), as graspable solids in the twins'
conventions, with a fixed held-out split.

Each source object is a set of convex pieces (its V-HACD decomposition). A library kind
`lib_NNN` (NNN its folder) is one closed, outward-oriented mesh: the union of its pieces,
each grown by INFLATE_SHARE of the object's size first, so that pieces touching along an
edge or a few tenths of a percent apart join into one solid (manifold3d does the union).
The solid rests on the face of its convex hull nearest its centre of mass (its most stable
pose: the centre of mass lies over that face), turned so its footprint's long axis is x,
its origin under the centre of mass, bottom at z = 0 (simulators/shapes.py's frame). A
kind has one size: the scale that gives it a narrowest footprint width drawn per kind from
WIDTH_RANGE_M (across the jaws of both configs/grippers/, 85 and 95 mm, with room to
spare), held within HEIGHT_RANGE_M and MAX_LENGTH_M. Objects without a valid mesh, in
several solids or without a scale meeting those ranges are not used (`library_shape`
refuses them; `python -m simulators.library` counts them).

Split: by the sha256 of the kind's name, EVAL_SHARE of the objects are held out
(`split_of`): "train" is for training data (simulators.dataset.generate_dataset), "eval"
for everything else (`cell eval`, every other make_world caller) and is the default.

Large kinds, training only: `lib_NNN_xl` is source object NNN sized by the LARGE_* ranges
(65–150 mm narrowest width, up to 230 mm high and long: a cereal box, a bowl, a drill),
in its source's split. A train-split stand-in is one with odds LARGE_SHARE, so that a
network trained on those scenes meets objects larger than any gripper here holds: a
network that saw only the graspable sizes took size for objectness and called a real
frame's bowls and cracker box background (README, "The open-world model").
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from simulators.geometry import TriMesh
from simulators.shapes import Shape

LIBRARY_PREFIX = "lib_"  # the kinds of library objects: lib_000 .. lib_999
N_SOURCE = 1000
SPLITS = ("train", "eval")
EVAL_SHARE = 0.2  # of the source objects, held out for evaluation
STAND_IN_SHARE = 2 / 3  # of the replaceable unseen objects of a scene, drawn from the library
WIDTH_RANGE_M = (0.03, 0.065)  # narrowest footprint width
HEIGHT_RANGE_M = (0.02, 0.12)
MAX_LENGTH_M = 0.12  # longest footprint extent
LARGE_SUFFIX = "_xl"
LARGE_SHARE = 0.3  # of the train split's stand-ins
LARGE_WIDTH_RANGE_M = (0.065, 0.15)
LARGE_HEIGHT_RANGE_M = (0.03, 0.23)
LARGE_MAX_LENGTH_M = 0.23
INFLATE_SHARE = 0.003  # growth of each piece, of the object's largest extent
_SIMPLIFY_SHARE = 0.2  # the union is simplified where that moves it less than this share of the growth
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


class UnusableObject(ValueError):
    """A source object that gives no library kind (why in the message)."""


def _hash01(text: str) -> float:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2.0**64


def split_of(kind: str) -> str:
    """The split of a library kind: "eval" for EVAL_SHARE of them, else "train"; fixed by
    the sha256 of the kind's name (a large kind's source's), so it never changes."""
    return "eval" if _hash01(kind.removesuffix(LARGE_SUFFIX)) < EVAL_SHARE else "train"


def split_kinds(split: str) -> tuple[str, ...]:
    """All kinds of a split, usable or not (library_shape tells)."""
    if split not in SPLITS:
        raise ValueError(f"unknown library split {split!r}; expected one of {', '.join(SPLITS)}")
    return tuple(k for k in (f"{LIBRARY_PREFIX}{i:03d}" for i in range(N_SOURCE)) if split_of(k) == split)


def _source_dir() -> Path:
    try:
        import pybullet_data
    except ImportError:
        raise ImportError("the object library (realism `library`) reads pybullet's meshes: "
                          "pip install pybullet (its pybullet_data holds random_urdfs)") from None
    return Path(pybullet_data.getDataPath()) / "random_urdfs"


def _pieces(path: Path) -> list[np.ndarray]:
    """The vertices of each object ("o") of a Wavefront file: the convex pieces."""
    pieces: list[list[list[float]]] = []
    for line in path.read_text().splitlines():
        if line.startswith("o "):
            pieces.append([])
        elif line.startswith("v "):
            pieces[-1].append([float(x) for x in line.split()[1:4]])
    return [np.array(p) for p in pieces if p]


def _solid(pieces: list[np.ndarray]) -> TriMesh:
    """One closed mesh: the union of the pieces' grown convex hulls."""
    import manifold3d

    size = float(np.ptp(np.vstack(pieces), axis=0).max())
    grow = INFLATE_SHARE * size * _CUBE_CORNERS
    hulls = [manifold3d.Manifold.hull_points((p[:, None, :] + grow[None]).reshape(-1, 3)) for p in pieces]
    union = manifold3d.Manifold.batch_boolean(hulls, manifold3d.OpType.Add)
    n_solids = len(union.decompose())
    if n_solids != 1:
        raise UnusableObject(f"its pieces form {n_solids} separate solids")
    mesh = union.simplify(_SIMPLIFY_SHARE * INFLATE_SHARE * size).to_mesh64()
    return TriMesh(np.asarray(mesh.vert_properties[:, :3], float),
                   np.asarray(mesh.tri_verts, np.int32))


def _centre_of_mass(mesh: TriMesh) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    return (det[:, None] * (a + b + c)).sum(axis=0) / (4.0 * det.sum())


def _resting(mesh: TriMesh) -> TriMesh:
    """The mesh on the hull face nearest its centre of mass (the foot of the perpendicular
    from an inner point to the nearest face of a convex solid lies inside that face, so
    the centre of mass is over it), long footprint axis along x, origin under the centre
    of mass, bottom at z = 0."""
    com = _centre_of_mass(mesh)
    hull = ConvexHull(mesh.vertices)
    normal = hull.equations[np.argmin(-(hull.equations[:, :3] @ com + hull.equations[:, 3])), :3]
    down = Rotation.align_vectors([[0.0, 0.0, -1.0]], [normal])[0].as_matrix()
    v = (mesh.vertices - com) @ down.T
    xy = v[:, :2] - v[:, :2].mean(0)
    _, _, axes = np.linalg.svd(xy, full_matrices=False)
    yaw = np.arctan2(axes[0, 1], axes[0, 0])
    v = v @ Rotation.from_euler("z", -yaw).as_matrix().T
    v[:, 2] -= v[:, 2].min()
    return TriMesh(v, mesh.triangles)


def _narrowest_width(xy: np.ndarray) -> float:
    """The footprint's narrowest width: across one of its hull edges (rotating calipers)."""
    hull = xy[ConvexHull(xy).vertices]
    edge = np.roll(hull, -1, axis=0) - hull
    normal = np.column_stack([-edge[:, 1], edge[:, 0]]) / np.linalg.norm(edge, axis=1)[:, None]
    return float(np.ptp(hull @ normal.T, axis=0).min())


def _scale(kind: str, mesh: TriMesh) -> float:
    """The kind's scale: its narrowest width drawn from WIDTH_RANGE_M (LARGE_WIDTH_RANGE_M
    for a large kind) by the kind's hash, moved into what the height and length ranges
    allow."""
    large = kind.endswith(LARGE_SUFFIX)
    widths = LARGE_WIDTH_RANGE_M if large else WIDTH_RANGE_M
    heights = LARGE_HEIGHT_RANGE_M if large else HEIGHT_RANGE_M
    max_length = LARGE_MAX_LENGTH_M if large else MAX_LENGTH_M
    v = mesh.vertices
    width, height = _narrowest_width(v[:, :2]), float(v[:, 2].max())
    length = float(np.ptp(v[:, :2], axis=0).max())
    lo = max(widths[0] / width, heights[0] / height)
    hi = min(widths[1] / width, heights[1] / height, max_length / length)
    if lo > hi:
        raise UnusableObject(f"no scale fits it to the {'large ' if large else 'gripper '}ranges "
                             f"(narrowest width : height : length = {width / height:.2f} : 1 : "
                             f"{length / height:.2f})")
    target = widths[0] + _hash01(kind + "/scale") * (widths[1] - widths[0])
    return float(np.clip(target / width, lo, hi))


@lru_cache(maxsize=None)
def _resting_solid(folder: str) -> TriMesh:
    """Source object `folder`'s solid at rest, unscaled: built once for its two sizes."""
    pieces = _pieces(_source_dir() / folder / f"{folder}.obj")
    if not pieces or any(len(p) < 4 or not np.isfinite(p).all() for p in pieces):
        raise UnusableObject("its mesh has empty or non-finite pieces")
    return _resting(_solid(pieces))


@lru_cache(maxsize=None)
def _library_mesh(kind: str) -> TriMesh:
    folder = kind.removesuffix(LARGE_SUFFIX).removeprefix(LIBRARY_PREFIX)
    if not kind.startswith(LIBRARY_PREFIX) or len(folder) != 3 or not folder.isdigit():
        raise KeyError(f"unknown library kind {kind!r}: expected {LIBRARY_PREFIX}000 .. "
                       f"{LIBRARY_PREFIX}{N_SOURCE - 1}, or one of those + {LARGE_SUFFIX!r}")
    try:
        mesh = _resting_solid(folder)
        return TriMesh(mesh.vertices * _scale(kind, mesh), mesh.triangles)
    except UnusableObject as exc:
        raise UnusableObject(f"{kind}: {exc}") from None


def library_shape(kind: str) -> Shape:
    """The Shape of library kind `kind` (module docstring); UnusableObject for a source
    object that gives none. Built once per process; every call returns its own arrays."""
    mesh = _library_mesh(kind)
    # Its top is not known to be flat: it carries nothing.
    return Shape(kind, TriMesh(mesh.vertices.copy(), mesh.triangles.copy()))


@dataclass
class StandIns:
    """Realism `library` in a scene: each unseen kind handed to it is replaced, with odds
    STAND_IN_SHARE, by a usable library kind of `split`, all drawn from `rng` (the effect's
    own stream)."""

    split: str
    rng: np.random.Generator

    def __post_init__(self) -> None:
        self._kinds = split_kinds(self.split)

    def __call__(self, kinds: list[str]) -> list[str]:
        return [self._draw() if self.rng.random() < STAND_IN_SHARE else k for k in kinds]

    def _draw(self) -> str:
        while True:  # the unusable ones (7 % of them) are drawn again
            kind = self._kinds[int(self.rng.integers(len(self._kinds)))]
            if self.split == "train" and self.rng.random() < LARGE_SHARE:
                kind += LARGE_SUFFIX
            try:
                library_shape(kind)
                return kind
            except UnusableObject:
                continue


def _census() -> dict[str, dict[str, int]]:
    """Kinds and usable kinds per split (builds every source object: ~15 s of CPU)."""
    out = {}
    for split in SPLITS:
        usable = 0
        for kind in split_kinds(split):
            try:
                library_shape(kind)
                usable += 1
            except UnusableObject:
                pass
        out[split] = {"kinds": len(split_kinds(split)), "usable": usable}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(_census()))
