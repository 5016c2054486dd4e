"""Seeded tabletop scenes mirroring the paper's grasping scenarios (Experiment section),
and the "Boxes" training worlds (make_boxes_world).

Base frame = robot base frame. The table top is the plane through (0.5, -0.1, 0) with a
seeded tilt of 0.2°–0.8°; every object stands on it (or on a flat top of another object)
with its z axis along the table normal, inside the pick area. Static structure: the table
slab, a fixture post outside the workspace box and the place bin.

A `Realism` (simulators/realism.py) other than OFF is applied to the finished scene from
its own random streams, so the objects stand where they stand without it: print, one-colour
scenes and the table's texture change colours; `background` adds structure in free space
(BACKGROUND_KINDS: a base plate over the edge of the objects' area, cables on the table, a
storage box beyond it, a wall behind the table) to World.static. `library` alone acts during
the layout: in scenarios 2–5 it hands some unseen kinds' places to library objects of one
split (simulators/library.py: StandIns; supports and the long can stay), laid out by the
same rules, so with it on the layout is another one.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from simulators import shapes
from simulators.geometry import (PENETRATION_TOL_M, TriMesh, convex_polygon_distance,
                                 footprint_xy, interpenetration_depth, objects_touching)
from simulators.library import SPLITS, StandIns
from simulators.realism import (Realism, assign_gloss, effect_rng, hsv_rgb, one_colour_palette,
                                print_inks, printed_surface, product_colour, table_surface)
from simulators.shapes import Shape, make_shape
from simulators.world import SimObject, World

SCENARIOS: dict[int, str] = {
    1: "seen rectangular blocks, not stacked, well apart",
    2: "unseen building-block shapes (prisms, arches, cylinders, chamfered cubes), randomly stacked",
    3: "everyday-like objects (mug, bottle, bowl, cans, boxes), not stacked",
    4: "more varied objects (doll, snack box, ball, cone, ring, capsule) including a long smooth can",
    5: "everyday-like objects, stacked",
    6: "contact stress: seen blocks, at least half touching a neighbour side by side",
}

PICK_MIN_XY_M = np.array([0.35, -0.18])
PICK_MAX_XY_M = np.array([0.60, 0.18])
TABLE_POINT_M = np.array([0.44, -0.10, 0.0])  # centre of the slab's top face
TABLE_SIZE_M = (0.78, 1.10, 0.03)  # x 0.05..0.83, y -0.65..0.45, thickness: both cameras see its far edge
TILT_RANGE_RAD = (math.radians(0.2), math.radians(0.8))
FIXTURE_XY_M = (0.80, 0.30)  # a post beyond the workspace box's max x (0.75), in both views
FIXTURE_SIZE_M = (0.06, 0.06, 0.25)
BIN_XY_M = (0.25, -0.42)  # under the place pose, inside the configs' bin box
BIN_HALF_SIZE_M, BIN_HEIGHT_M, BIN_WALL_M = 0.14, 0.08, 0.005

SEEN_GAP_M = 0.046  # > 0.045: room for an 8 mm finger plus clearance between blocks
UNSEEN_GAP_M = 0.03  # between objects standing on the table in scenarios 2–5
TOUCH_GAP_RANGE_M = (0.0002, 0.0008)  # side-by-side contact gaps in scenario 6 (<= 1 mm)
TOUCH_TOL_M = 0.001  # "touching" for the scenario statistics
SUPPORT_TOL_M = 1e-5  # a stacked object's bottom must lie on its support within this
_MAX_SCENE_ATTEMPTS = 60
_MAX_POSE_TRIES = 200

UNSEEN_BLOCK_KINDS = ("cylinder", "pillar", "triangular_prism", "arch", "chamfered_cube",
                      "half_cylinder")
EVERYDAY_KINDS = ("mug", "bottle", "bowl", "soda_can", "snack_box", "soap_bar")
VARIED_KINDS = ("doll", "snack_box", "ball", "cone", "ring", "capsule", "mug")
STACK_SUPPORT_KINDS = {2: ("cylinder", "arch", "chamfered_cube"),
                       5: ("snack_box", "soap_bar", "soda_can")}
STACK_TOP_KINDS = {2: ("cylinder", "triangular_prism", "arch", "chamfered_cube", "half_cylinder"),
                   5: ("snack_box", "soap_bar", "mug", "bowl", "soda_can")}

# The "Boxes" training worlds (paper: Boxes dataset): seen blocks only.
BOXES_SCENARIO = 0  # World.scenario of a boxes world, and its random stream
BOXES_N_BLOCKS = (3, 10)
BOXES_ROW_LENGTHS = (2, 4)  # blocks per side-by-side contact row
BOXES_APART_GAP_RANGE_M = (0.003, 0.03)  # per scene: loose blocks from nearly touching to finger room
# A stacked block may rest right against a neighbour (as in a real pile); the xy clearance
# to every object but its support only has to rule out overlap.
BOXES_STACK_GAP_M = TOUCH_GAP_RANGE_M[0] / 2

# Background structure (realism `background`), placed in free space after the objects.
BACKGROUND_KINDS = ("base_plate", "cable", "storage_box", "back_wall")
BACKGROUND_GAP_M = 0.012  # footprint clearance to objects, fixture, bin and other structure
TABLE_MARGIN_M = 0.01  # structure on the table keeps this far inside the slab's top
PLATE_RADIUS_RANGE_M = (0.06, 0.09)  # half size of the plate
PLATE_HEIGHT_RANGE_M = (0.010, 0.020)
PLATE_REACH_RANGE_M = (-0.02, 0.03)  # into the objects' area over its edge (< 0: short of it)
CABLE_RADIUS_RANGE_M = (0.0025, 0.005)
CABLE_OFFSET_RANGE_M = (-0.02, 0.07)  # of a cable's line outside an edge of the objects' area
CABLE_SEGMENT_M = 0.04  # a cable is a chain of capsules this long
CABLE_MIN_LENGTH_M = 0.16  # shorter free runs are not laid
CABLES_PER_SCENE = (1, 3)
WALL_X_M = -0.30  # behind the table's near edge (x 0.05), beyond the robot's base
FLOOR_Z_M = -0.9  # where the wall stands (simulators.physics puts its floor there too)


class ScenarioError(RuntimeError):
    """No scene satisfying the scenario's constraints was found for this seed."""


def _rz(yaw_rad: float, xyz=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_rad).as_matrix()
    T[:3, 3] = xyz
    return T


def _pose_on_table(world: World, R_base_table: np.ndarray, x: float, y: float,
                   yaw_rad: float) -> np.ndarray:
    """T_base_obj of an object standing on the table top at base (x, y), yawed about the
    table normal."""
    T = _rz(yaw_rad)
    T[:3, :3] = R_base_table @ T[:3, :3]
    T[:3, 3] = (x, y, world.table_height_at(x, y))
    return T


@dataclass(frozen=True)
class _Placed:
    obj: SimObject
    shape: Shape
    footprint_xy: np.ndarray  # convex hull of the xy projection, base frame


@dataclass
class _Layout:
    """Places shapes on the tilted table one by one, keeping xy footprint clearances (the
    room vertically descending fingers need) as it goes."""

    R_base_table: np.ndarray
    world: World
    rng: np.random.Generator
    stand_ins: StandIns | None = None  # realism `library`
    placed: list[_Placed] = field(default_factory=list)

    def unseen(self, kinds: list[str]) -> list[str]:
        """Unseen kinds as drawn, some replaced by library kinds when `library` is on."""
        return kinds if self.stand_ins is None else self.stand_ins(kinds)

    def _candidate(self, shape: Shape, T_base_obj: np.ndarray) -> SimObject:
        return SimObject(obj_id=len(self.placed), kind=shape.kind, seen=shape.seen,
                         vertices_obj=shape.mesh.vertices, triangles=shape.mesh.triangles,
                         T_base_obj=T_base_obj, slippery=shape.slippery)

    def _accept(self, obj: SimObject, shape: Shape, min_gap_m: float,
                near: tuple[SimObject, ...] = (), near_gap_m: float = 0.0) -> bool:
        """Keep obj if it lies in the pick area, min_gap_m from every placed object except
        those in `near` (its support or row mates), which need only near_gap_m."""
        hull = footprint_xy(obj)
        if np.any(hull < PICK_MIN_XY_M) or np.any(hull > PICK_MAX_XY_M):
            return False
        for other in self.placed:
            gap = near_gap_m if any(other.obj is o for o in near) else min_gap_m
            if gap > 0.0 and convex_polygon_distance(hull, other.footprint_xy) < gap:
                return False
        self.placed.append(_Placed(obj, shape, hull))
        return True

    def on_table(self, shape: Shape, min_gap_m: float) -> SimObject | None:
        r = shape.footprint_radius_m
        lo, hi = PICK_MIN_XY_M + 0.5 * r, PICK_MAX_XY_M - 0.5 * r
        for _ in range(_MAX_POSE_TRIES):
            x, y = self.rng.uniform(lo, hi)
            yaw = self.rng.uniform(-np.pi, np.pi)
            obj = self._candidate(shape, _pose_on_table(self.world, self.R_base_table, x, y, yaw))
            if self._accept(obj, shape, min_gap_m):
                return obj
        return None

    def on_top(self, shape: Shape, support: SimObject, support_shape: Shape,
               min_gap_m: float) -> SimObject | None:
        """Stand `shape` on the flat top of `support`, its origin (footprint centre) over
        the inner half of that face so it rests stably."""
        hx, hy = support_shape.support_half_extents_m
        for _ in range(_MAX_POSE_TRIES // 4):
            dx, dy = self.rng.uniform(-0.5, 0.5, 2) * (hx, hy)
            T_support_obj = _rz(self.rng.uniform(-np.pi, np.pi), (dx, dy, support_shape.height_m))
            obj = self._candidate(shape, support.T_base_obj @ T_support_obj)
            if self._accept(obj, shape, min_gap_m, near=(support,)):
                return obj
        return None

    def beside(self, shape: Shape, neighbour: SimObject, neighbour_shape: Shape,
               row: tuple[SimObject, ...], min_gap_m: float) -> SimObject | None:
        """Put a block next to `neighbour` with the same yaw, a face against one of its
        side faces (gap in TOUCH_GAP_RANGE_M), partly offset along that face. Blocks of the
        same `row` (neighbour included) may be that close; all others need min_gap_m."""
        half_n = np.abs(neighbour_shape.mesh.vertices[:, :2]).max(0)
        half_s = np.abs(shape.mesh.vertices[:, :2]).max(0)
        for _ in range(_MAX_POSE_TRIES // 4):
            axis = int(self.rng.integers(2))
            side = self.rng.choice([-1.0, 1.0])
            offset = np.zeros(3)
            offset[axis] = side * (half_n[axis] + half_s[axis] + self.rng.uniform(*TOUCH_GAP_RANGE_M))
            offset[1 - axis] = self.rng.uniform(-0.3, 0.3) * min(half_n[1 - axis], half_s[1 - axis])
            obj = self._candidate(shape, neighbour.T_base_obj @ _rz(0.0, offset))
            if self._accept(obj, shape, min_gap_m, near=row, near_gap_m=TOUCH_GAP_RANGE_M[0] / 2):
                return obj
        return None


def _table_rotation(rng: np.random.Generator) -> np.ndarray:
    """R_base_table: a tilt of 0.2°–0.8° about a random horizontal axis."""
    tilt = rng.uniform(*TILT_RANGE_RAD)
    azimuth = rng.uniform(-np.pi, np.pi)
    axis = np.array([-np.sin(azimuth), np.cos(azimuth), 0.0])
    return Rotation.from_rotvec(tilt * axis).as_matrix()


def _static_structure(world: World, R_base_table: np.ndarray) -> list[SimObject]:
    slab = shapes.box_mesh(*TABLE_SIZE_M).transformed(_rz(0.0, (0.0, 0.0, -TABLE_SIZE_M[2])))
    bin_mesh = shapes.place_bin(BIN_HALF_SIZE_M, BIN_HEIGHT_M, BIN_WALL_M)
    items = [
        ("table", slab, TABLE_POINT_M[:2], (150, 130, 110)),
        ("fixture_post", shapes.box_mesh(*FIXTURE_SIZE_M), FIXTURE_XY_M, (70, 70, 75)),
        ("place_bin", bin_mesh, BIN_XY_M, (60, 90, 160)),
    ]
    return [SimObject(obj_id=-(i + 1), kind=kind, seen=False, vertices_obj=mesh.vertices,
                      triangles=mesh.triangles, color_rgb=rgb,
                      T_base_obj=_pose_on_table(world, R_base_table, x, y, 0.0))
            for i, (kind, mesh, (x, y), rgb) in enumerate(items)]


# ---------------------------------------------------------------- scenario builders
def _spread(layout: _Layout, kinds: list[str], min_gap_m: float) -> bool:
    """Place kinds on the table, largest footprint first (they are hardest to fit)."""
    for s in sorted((make_shape(k) for k in kinds), key=lambda s: -s.footprint_radius_m):
        if layout.on_table(s, min_gap_m) is None:
            return False
    return True


def _seen_apart(layout: _Layout) -> bool:
    n = int(layout.rng.integers(5, 8))
    return _spread(layout, list(layout.rng.choice(list(shapes.SEEN_BLOCK_SIZES_M), n)), SEEN_GAP_M)


def _everyday(layout: _Layout) -> bool:
    n = int(layout.rng.integers(4, 7))
    kinds = list(layout.rng.choice(EVERYDAY_KINDS, n, replace=False))
    return _spread(layout, layout.unseen(kinds), UNSEEN_GAP_M)


def _varied(layout: _Layout) -> bool:
    n = int(layout.rng.integers(5, 8))
    others = list(layout.rng.choice(VARIED_KINDS, n - 1, replace=False))
    return _spread(layout, ["long_can", *layout.unseen(others)], UNSEEN_GAP_M)


def _stacked(layout: _Layout, scenario: int, pool: tuple[str, ...]) -> bool:
    """Ground objects (some able to carry others) plus stacked ones: enough stacks that at
    least 30 % of the objects rest on or carry another, sometimes a three-high tower."""
    rng = layout.rng
    n = int(rng.integers(5, 8))
    n_top = math.ceil(0.3 * n / 2) + int(rng.integers(0, 2))
    supports = list(rng.choice(STACK_SUPPORT_KINDS[scenario], n_top))
    ground = supports + layout.unseen(list(rng.choice(pool, n - 2 * n_top)))
    if not _spread(layout, ground, UNSEEN_GAP_M):
        return False
    return _stack(layout, STACK_TOP_KINDS[scenario], n_top, UNSEEN_GAP_M / 2)


def _stack(layout: _Layout, top_kinds: Sequence[str], n_top: int, min_gap_m: float) -> bool:
    """Stand n_top objects of random top_kinds on random flat tops among the placed
    objects, each on a different one; a stacked one may carry the next (a tower)."""
    rng = layout.rng
    carriers = [(p.obj, p.shape) for p in layout.placed if p.shape.support_half_extents_m is not None]
    rng.shuffle(carriers)
    for _ in range(n_top):
        if not carriers:
            return False
        support, support_shape = carriers.pop()
        top = make_shape(layout.unseen([str(rng.choice(top_kinds))])[0])
        obj = layout.on_top(top, support, support_shape, min_gap_m)
        if obj is None:
            return False
        if top.support_half_extents_m is not None and rng.random() < 0.3:
            carriers.append((obj, top))  # may become the middle of a tower
    return True


def _seen_touching(layout: _Layout) -> bool:
    """Two or three rows of 2–3 blocks in side-by-side contact, plus loose blocks."""
    rng = layout.rng
    n = int(rng.integers(6, 9))
    rows = [int(rng.integers(2, 4)) for _ in range(int(rng.integers(2, 4)))]
    while sum(rows) > n:
        rows.pop()
    kinds = list(rng.choice(list(shapes.SEEN_BLOCK_SIZES_M), n))
    for length in rows:
        if not _row(layout, kinds, length, SEEN_GAP_M):
            return False
    return _spread(layout, kinds, SEEN_GAP_M)


def _row(layout: _Layout, kinds: list[str], length: int, min_gap_m: float) -> bool:
    """A chain of `length` blocks (kinds popped from the end of `kinds`), each in
    side-by-side contact with the previous one, min_gap_m from everything else."""
    prev_shape = make_shape(kinds.pop())
    prev = layout.on_table(prev_shape, min_gap_m)
    row: tuple[SimObject, ...] = ()
    for _ in range(length - 1):
        if prev is None:
            return False
        row += (prev,)
        shape = make_shape(kinds.pop())
        prev, prev_shape = layout.beside(shape, prev, prev_shape, row, min_gap_m), shape
    return prev is not None


def _row_lengths(n_blocks: int, rng: np.random.Generator) -> list[int]:
    """Split n_blocks into contact rows of BOXES_ROW_LENGTHS blocks (none for fewer than
    2); a single one left over joins the last row."""
    rows: list[int] = []
    while n_blocks - sum(rows) >= 2:
        rows.append(min(int(rng.integers(BOXES_ROW_LENGTHS[0], BOXES_ROW_LENGTHS[1] + 1)),
                        n_blocks - sum(rows)))
    if rows and sum(rows) < n_blocks:
        rows[-1] += 1
    return rows


def _boxes(layout: _Layout) -> bool:
    """3–10 seen blocks in a random mix of contact rows, loose blocks and blocks stacked
    on blocks. A scene's style is drawn first: no rows (loose and stacked), some rows, or
    most of the blocks in rows — so the set holds scenes where most blocks touch."""
    rng = layout.rng
    n = int(rng.integers(BOXES_N_BLOCKS[0], BOXES_N_BLOCKS[1] + 1))
    kinds = list(rng.choice(list(shapes.SEEN_BLOCK_SIZES_M), n))
    style = int(rng.integers(3))
    if style == 0:
        n_rowed = 0
    elif style == 1:
        n_rowed = int(rng.integers(2, n // 2 + 2))
    else:
        n_rowed = n // 2 + 1 + int(rng.integers(0, n - n // 2))
    n_top = int(rng.integers(0, min(n - n_rowed, n // 2) + 1))
    gap = float(rng.uniform(*BOXES_APART_GAP_RANGE_M))
    for length in _row_lengths(n_rowed, rng):
        if not _row(layout, kinds, length, gap):
            return False
    # The stacked blocks draw their own kinds; the rest of `kinds` stands loose.
    return (_spread(layout, kinds[n_top:], gap)
            and _stack(layout, list(shapes.SEEN_BLOCK_SIZES_M), n_top, BOXES_STACK_GAP_M))


def _build(scenario: int, layout: _Layout) -> bool:
    if scenario == 1:
        return _seen_apart(layout)
    if scenario == 2:
        return _stacked(layout, 2, UNSEEN_BLOCK_KINDS)
    if scenario == 3:
        return _everyday(layout)
    if scenario == 4:
        return _varied(layout)
    if scenario == 5:
        return _stacked(layout, 5, EVERYDAY_KINDS)
    return _seen_touching(layout)


def _meets_targets(scenario: int, world: World) -> bool:
    if scenario in (2, 5):
        return stacked_or_touching_fraction(world) >= 0.3
    if scenario == 6:
        return stacked_or_touching_fraction(world) >= 0.5
    return True


def _distinct_colours(n: int, rng: np.random.Generator) -> list[tuple[int, int, int]]:
    """n evenly spaced hues from a random start: saturated, pairwise distinct."""
    h0 = rng.random()
    return [tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb((h0 + i / n) % 1.0, 0.75, 0.9))
            for i in range(n)]


def _generate(scenario: int, seed: int, build: Callable[[_Layout], bool],
              meets_targets: Callable[[World], bool], what: str, realism: Realism,
              stand_ins: StandIns | None = None) -> World:
    """A world on a freshly tilted table: layouts from `build` (with `stand_ins` for
    its unseen kinds) until one meets the targets, then the scene effects of `realism`."""
    rng = np.random.default_rng([seed, scenario])
    R_base_table = _table_rotation(rng)
    world = World(table_normal=R_base_table[:, 2].copy(), table_point=TABLE_POINT_M.copy(),
                  seed=seed, scenario=scenario)
    world.static = _static_structure(world, R_base_table)
    for _ in range(_MAX_SCENE_ATTEMPTS):
        layout = _Layout(R_base_table, world, rng, stand_ins)
        if not build(layout):
            continue
        world.objects = [p.obj for p in layout.placed]
        if meets_targets(world):
            for obj, rgb in zip(world.objects, _distinct_colours(len(world.objects), rng)):
                obj.color_rgb = rgb
            world.touch()
            _apply_realism(world, R_base_table, realism)
            return world
    raise ScenarioError(f"{what}, seed {seed}: no valid scene after {_MAX_SCENE_ATTEMPTS} attempts")


def make_world(scenario: int, seed: int, realism: Realism = Realism.OFF,
               split: str = "eval") -> World:
    """The scene of `scenario` (see SCENARIOS) for `seed` with the scene effects of
    `realism` (the same objects in the same places whatever it is, but for `library`,
    whose objects come from the library's `split`: "eval", held out, unless it is
    training data, "train"); identical for identical inputs."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario}; expected one of {sorted(SCENARIOS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown library split {split!r}; expected one of {', '.join(SPLITS)}")
    stand_ins = StandIns(split, effect_rng(seed, scenario, "library")) if realism.library else None
    return _generate(scenario, seed, lambda layout: _build(scenario, layout),
                     lambda world: _meets_targets(scenario, world), f"scenario {scenario}", realism,
                     stand_ins)


def make_boxes_world(seed: int, realism: Realism = Realism.OFF) -> World:
    """A "Boxes" training world for `seed` (World.scenario = BOXES_SCENARIO): seen blocks
    only, touching in rows, loose and stacked (see _boxes), with the scene effects of
    `realism`; identical for identical inputs."""
    return _generate(BOXES_SCENARIO, seed, _boxes, lambda world: True, "boxes world", realism)


# ---------------------------------------------------------------- realism: scene effects
def _apply_realism(world: World, R_base_table: np.ndarray, realism: Realism) -> None:
    """The scene effects of `realism` on a finished world, each from its own stream."""
    if realism == Realism.OFF:
        return
    world.realism = realism

    def stream(effect: str) -> np.random.Generator:
        return effect_rng(world.seed, world.scenario, effect)

    palette = None
    if realism.one_colour:
        palette = one_colour_palette(stream("one_colour"), len(world.objects))
    for obj, rgb in zip(world.objects, palette or ()):
        obj.color_rgb = rgb
    if realism.print:
        _print_objects(world, stream("print"), shared=palette is not None)
    if realism.table:
        table = next(s for s in world.static if s.kind == "table")
        table.surface = table_surface(stream("table"))
        table.color_rgb = table.surface.base_rgb
    if realism.background:
        world.static += _background_structure(world, R_base_table, stream("background"))
    if realism.sensor:
        rng = stream("sensor")
        for obj in world.objects:
            obj.gloss = assign_gloss(obj.kind, rng)
    world.touch()


def _print_objects(world: World, rng: np.random.Generator, shared: bool) -> None:
    """Models printed products: each object gets a product-like base colour and a print
    (realism.printed_surface); in a one-colour scene (`shared`) the objects keep their
    shared colour and share the inks too, as one product's packaging does."""
    inks = print_inks(rng, world.objects[0].color_rgb) if shared and world.objects else None
    for obj in world.objects:
        if not shared:
            obj.color_rgb = product_colour(rng)
        v = obj.vertices_obj
        obj.surface = printed_surface(rng, obj.color_rgb, v.min(0), v.max(0),
                                      inks or print_inks(rng, obj.color_rgb))


@dataclass
class _FreeSpace:
    """The footprints background structure keeps BACKGROUND_GAP_M from, and the table top
    that structure on the table stays on."""

    hulls: list[np.ndarray]
    table_min_xy: np.ndarray
    table_max_xy: np.ndarray

    def fits(self, obj: SimObject) -> bool:
        hull = footprint_xy(obj)
        on_table = np.all(hull >= self.table_min_xy) and np.all(hull <= self.table_max_xy)
        return bool(on_table) and all(convex_polygon_distance(hull, h) >= BACKGROUND_GAP_M
                                      for h in self.hulls)

    def take(self, objs: list[SimObject]) -> None:
        self.hulls += [footprint_xy(o) for o in objs]


def _structure(kind: str, mesh: TriMesh, T_base_obj: np.ndarray,
               rgb: tuple[int, int, int], gloss: float = 0.0) -> SimObject:
    return SimObject(obj_id=0, kind=kind, seen=False,  # numbered by _background_structure
                     vertices_obj=mesh.vertices, triangles=mesh.triangles, T_base_obj=T_base_obj,
                     color_rgb=rgb, gloss=gloss)


def _background_structure(world: World, R_base_table: np.ndarray,
                          rng: np.random.Generator) -> list[SimObject]:
    """Structure a real cell has in view (BACKGROUND_KINDS), each item in free space: clear
    of every object's footprint, of the fixture and bin, and of each other."""
    half = np.array(TABLE_SIZE_M[:2]) / 2 - TABLE_MARGIN_M
    free = _FreeSpace([footprint_xy(o) for o in world.objects]
                      + [footprint_xy(s) for s in world.static if s.kind != "table"],
                      TABLE_POINT_M[:2] - half, TABLE_POINT_M[:2] + half)
    added: list[SimObject] = []
    n_cables = int(rng.integers(CABLES_PER_SCENE[0], CABLES_PER_SCENE[1] + 1))
    for build in (_base_plate, _storage_box, *[_cable] * n_cables):
        items = build(world, R_base_table, rng, free)
        free.take(items)
        added += items
    wall = shapes.box_mesh(0.02, TABLE_SIZE_M[1] + 0.3, 1.5)
    paint = hsv_rgb(rng.uniform(0.05, 0.15), rng.uniform(0.0, 0.1), rng.uniform(0.75, 0.92))
    added.append(_structure("back_wall", wall, _rz(0.0, (WALL_X_M, TABLE_POINT_M[1], FLOOR_Z_M)), paint))
    for i, obj in enumerate(added):
        obj.obj_id = -(len(world.static) + i + 1)
    return added


def _base_plate(world: World, R_base_table: np.ndarray, rng: np.random.Generator,
                free: _FreeSpace) -> list[SimObject]:
    """Models the mounting plate of a robot or fixture next to the objects: a disc or a
    square plate 10–20 mm high, aluminium or black, over an edge of the objects' area
    (up to 30 mm into it, or short of it by up to 20 mm: it always straddles the edge of
    the pick area perception crops to). [] when no such place is free."""
    r = rng.uniform(*PLATE_RADIUS_RANGE_M)
    height = rng.uniform(*PLATE_HEIGHT_RANGE_M)
    disc = rng.random() < 0.5
    mesh = shapes.cylinder(r, height).mesh if disc else shapes.box_mesh(2 * r, 2 * r, height)
    aluminium = rng.random() < 0.6
    rgb = hsv_rgb(0.6, 0.03, rng.uniform(0.62, 0.78)) if aluminium else \
        hsv_rgb(0.0, 0.0, rng.uniform(0.12, 0.22))
    for _ in range(_MAX_POSE_TRIES):
        side = int(rng.integers(4))  # edge x min, x max, y min, y max of the objects' area
        axis, sign = side // 2, (-1.0, 1.0)[side % 2]
        centre = rng.uniform(PICK_MIN_XY_M, PICK_MAX_XY_M)
        edge = (PICK_MIN_XY_M, PICK_MAX_XY_M)[side % 2][axis]
        centre[axis] = edge + sign * (r - rng.uniform(*PLATE_REACH_RANGE_M))
        plate = _structure("base_plate", mesh, _pose_on_table(world, R_base_table, *centre, 0.0),
                           rgb, gloss=0.6 if aluminium else 0.1)
        if free.fits(plate):
            return [plate]
    return []


def _storage_box(world: World, R_base_table: np.ndarray, rng: np.random.Generator,
                 free: _FreeSpace) -> list[SimObject]:
    """Models a box or crate standing on the table beyond the objects' area (x above it,
    towards the far edge System I sees and under System II's camera): cardboard or
    coloured plastic, 50–120 mm high. [] when no place is free."""
    sx, sy, sz = rng.uniform(0.08, 0.12), rng.uniform(0.12, 0.22), rng.uniform(0.05, 0.12)
    mesh = shapes.box_mesh(sx, sy, sz)
    cardboard = rng.random() < 0.5
    rgb = hsv_rgb(0.08, 0.45, rng.uniform(0.55, 0.75)) if cardboard else \
        hsv_rgb(rng.random(), rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.6))
    x_lo = PICK_MAX_XY_M[0] + BACKGROUND_GAP_M + sx / 2
    x_hi = TABLE_POINT_M[0] + TABLE_SIZE_M[0] / 2 - TABLE_MARGIN_M - sx / 2 - 0.02
    for _ in range(_MAX_POSE_TRIES // 4):
        x, y = rng.uniform(x_lo, x_hi), rng.uniform(-0.45, 0.30)
        box = _structure("storage_box", mesh,
                         _pose_on_table(world, R_base_table, x, y, rng.uniform(-0.3, 0.3)), rgb)
        if free.fits(box):
            return [box]
    return []


def _cable(world: World, R_base_table: np.ndarray, rng: np.random.Generator,
           free: _FreeSpace) -> list[SimObject]:
    """Models a cable lying on the table (a camera, gripper or power lead): a 5–10 mm tube
    wiggling along an edge of the objects' area, partly over it where that is free, as a
    chain of capsules (a convex static body each). The longest free run of its path, at
    least CABLE_MIN_LENGTH_M; [] when there is none."""
    radius = rng.uniform(*CABLE_RADIUS_RANGE_M)
    rgb = [hsv_rgb(0.0, 0.0, 0.1), hsv_rgb(0.0, 0.0, 0.45), hsv_rgb(0.6, 0.7, 0.55),
           hsv_rgb(0.07, 0.85, 0.9)][int(rng.choice(4, p=[0.6, 0.15, 0.15, 0.1]))]
    min_segments = math.ceil(CABLE_MIN_LENGTH_M / CABLE_SEGMENT_M)
    for _ in range(_MAX_POSE_TRIES // 20):
        side = int(rng.integers(4))
        axis, sign = side // 2, (-1.0, 1.0)[side % 2]
        edge = (PICK_MIN_XY_M, PICK_MAX_XY_M)[side % 2][axis]
        s = np.arange(PICK_MIN_XY_M[1 - axis] - 0.15, PICK_MAX_XY_M[1 - axis] + 0.15, CABLE_SEGMENT_M)
        wavelength, phase = rng.uniform(0.15, 0.4), rng.uniform(0, 2 * np.pi)
        wiggle = rng.uniform(0.005, 0.02) * np.sin(2 * np.pi * s / wavelength + phase)
        path = np.empty((len(s), 2))
        path[:, 1 - axis] = s
        path[:, axis] = edge + sign * (rng.uniform(*CABLE_OFFSET_RANGE_M) + wiggle)
        links = [_cable_link(world, R_base_table, a, b, radius, rgb)
                 for a, b in zip(path[:-1], path[1:])]
        run = _longest_run([free.fits(link) for link in links])
        if run.stop - run.start >= min_segments:
            return links[run]
    return []


def _cable_link(world: World, R_base_table: np.ndarray, a: np.ndarray, b: np.ndarray,
                radius: float, rgb: tuple[int, int, int]) -> SimObject:
    """A capsule lying on the table whose end spheres are centred over a and b: links of a
    chain overlap in their end spheres, one smooth tube."""
    d = b - a
    mesh = shapes.capsule(radius, float(np.linalg.norm(d)) + 2 * radius).mesh
    T = _pose_on_table(world, R_base_table, *((a + b) / 2), float(np.arctan2(d[1], d[0])))
    return _structure("cable", mesh, T, rgb)


def _longest_run(ok: list[bool]) -> slice:
    """The longest stretch of consecutive True values."""
    best, start = slice(0, 0), None
    for i, flag in enumerate([*ok, False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start > best.stop - best.start:
                best = slice(start, i)
            start = None
    return best


# ---------------------------------------------------------------- scene statistics and checks
def stacked_or_touching_fraction(world: World, tol_m: float = TOUCH_TOL_M) -> float:
    """Fraction of the objects on the table that rest on, carry or touch another one."""
    objs = world.objects_on_table()
    if not objs:
        return 0.0
    touching = set()
    for i, a in enumerate(objs):
        for b in objs[i + 1:]:
            if objects_touching(a, b, tol_m):
                touching.update((a.obj_id, b.obj_id))
    return len(touching) / len(objs)


def _heights_above_table(world: World, obj: SimObject) -> np.ndarray:
    return (obj.vertices_base() - world.table_point) @ world.table_normal


def physical_problems(world: World) -> list[str]:
    """What is physically wrong with the objects on the table (empty when nothing):
    tilted off the table normal, sinking into the table, floating, or interpenetrating
    each other or the static structure (the table itself is checked as a plane)."""
    problems = []
    objs = world.objects_on_table()
    heights = {o.obj_id: _heights_above_table(world, o) for o in objs}
    for o in objs:
        if not np.allclose(o.T_base_obj[:3, 2], world.table_normal, atol=1e-9):
            problems.append(f"object {o.obj_id} ({o.kind}) is not upright on the table")
        bottom = heights[o.obj_id].min()
        if bottom < -SUPPORT_TOL_M:
            problems.append(f"object {o.obj_id} ({o.kind}) sinks {-bottom:.2e} m into the table")
        elif bottom > SUPPORT_TOL_M and not any(
                abs(heights[s.obj_id].max() - bottom) < SUPPORT_TOL_M
                and objects_touching(o, s, SUPPORT_TOL_M) for s in objs if s is not o):
            problems.append(f"object {o.obj_id} ({o.kind}) floats {bottom:.2e} m above the table")
    others = objs + [s for s in world.static if s.kind != "table"]
    for i, a in enumerate(objs):
        for b in others[i + 1:]:
            depth = interpenetration_depth(a, b)
            if depth > PENETRATION_TOL_M:
                problems.append(f"objects {a.obj_id} ({a.kind}) and {b.obj_id} ({b.kind}) "
                                f"interpenetrate by {depth:.2e} m")
    return problems
