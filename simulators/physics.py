"""MuJoCo physics for the simulated cell (`sim.physics: mujoco`): grasp outcomes from contact
dynamics instead of the gripper twin's geometric rules.

The MuJoCo scene mirrors the twins' World:
  * static structure: the tilted table slab and the fixture post as boxes (their meshes are
    boxes), the place bin as a floor and four walls, a floor plane far below the table;
  * every object as a free body. Its collision geometry comes from its mesh: a convex mesh
    is one convex hull (MuJoCo mesh geoms collide as convex hulls), a non-convex one (mug,
    bowl, ring, arch, doll, bottle) is cut into convex parts by CoACD (`convex_parts`;
    decompositions are cached by mesh hash: shipped in simulators/convex_parts/, computed
    parts are kept in the user's cache folder). Mass, centre of mass and inertia come from
    the mesh's volume and a density per kind (`MATERIALS`), so do the friction coefficients
    (the long can is smooth: it slides out of the jaws when lifted, because 2 μ F < m g);
  * the gripper: a hand body (the palm box, its underside finger_length_m above the tips,
    palm_width_m × palm_thickness_m; two finger bodies on it, each a pad box of
    finger_thickness × finger_width × finger_depth with its inner face at ±opening/2,
    centred at the TCP as in gripper_twin.py, and a finger link from the pad up to the
    palm) that follows a mocap body placed at the arm twin's TCP sample by sample through
    a weld (soft: a finger landing on an object holds the hand up instead of crushing it).
    The fingers slide on the palm, coupled by a joint equality, driven by one position
    actuator on their summed travel whose force is limited to the gripper's grip force
    (`GripperSpec.grip_force_n`); closing, opening and pre-shaping (to a given opening,
    before a rim grasp) ramp its target at the full stroke per close_time_s, as a real
    gripper's speed setting; the gripper twin ends a close once `jaws_stopped()`.

Timestep 2 ms, implicitfast integrator, elliptic friction cones (impratio 10), Newton
solver, sleeping islands (objects at rest drop out of the pipeline until something touches
them: ~10 µs a step instead of ~100 in a resting scene); contacts of objects and pads use solref (0.004, 1), solimp (0.95, 0.99, 0.001) as
the Robotiq 2F-85 pads of mujoco_menagerie. Objects carry geom priority 1, so their own
friction (sliding, torsional, rolling: condim 6) applies against table, bin and palm;
pad–object contacts are explicit pairs with the object's grip friction (condim 4).

SimContext drives it: `set_tcp` sets the mocap target, `advance(dt)` steps dt of simulated
time (the mocap moves to the target in the first step, the weld pulls the hand along). The
engine writes the objects' poses back into World (SimObject.T_base_obj, world.touch()) once
they moved more than SYNC_TOL_M / SYNC_TOL_RAD, so the camera twin renders what physics
left. Every run is deterministic: same scene, same commands, same outcome to the bit.
Counters (`steps`, `wall_s`, per-attempt `attempts`) report what the physics cost.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from scipy.spatial import ConvexHull

from hal.specs import GripperSpec
from simulators.geometry import signed_volume
from simulators.library import LIBRARY_PREFIX
from simulators.world import SimObject, World

if TYPE_CHECKING:
    from simulators.context import SimContext

TIMESTEP_S = 0.002
CHUNK_S = 0.008  # longest stretch stepped without updating the jaw ramp (one arm sample)
SYNC_TOL_M = 1e-5  # a pose change below this (and SYNC_TOL_RAD) is not written back
SYNC_TOL_RAD = 1e-4
REST_LIN_M_S = 0.005  # an object slower than this (and REST_ANG_RAD_S) is at rest
REST_ANG_RAD_S = 0.05
SETTLE_MAX_S = 3.0  # settling a scene ends once everything rests, at the latest after this
SETTLE_REST_S = 0.1  # ... for this long
RELEASE_MAX_S = 1.5  # after opening, wait at most this long for a dropped object to rest
RELEASE_CHUNK_S = 0.04
SLIP_CONFIRM_S = 0.03  # a held object out of contact with a pad this long has slipped
BLOCKED_LAG_M = 0.002  # the hand this far behind its target along the tool axis: blocked
PRESS_M = 0.01  # the jaw target runs this far past fully closed / open: full force
JAW_STILL_M_S = 0.002  # jaw travel slower than this: the pads have stopped
PALM_HEIGHT_M = 0.05  # the palm box (its footprint is the spec's palm_width_m × palm_thickness_m)
HAND_MASS_KG = 0.8
FINGER_MASS_KG = 0.05
FINGER_ARMATURE_KG = 0.5  # reflected inertia of the jaw drive (keeps the servo stable)
FLOOR_Z_M = -0.9
OFF_TABLE_DROP_M = 0.1  # an object this far below the table top has fallen off it
PARK_TCP_M = (0.45, 0.0, 0.6)  # where the hand waits until the arm reports its TCP
CONTACT_SOLREF = (0.004, 1.0)
CONTACT_SOLIMP = (0.95, 0.99, 0.001)
COACD_PARAMS = dict(threshold=0.05, max_convex_hull=12, resolution=1000, mcts_nodes=10,
                    mcts_iterations=60, mcts_max_depth=2, preprocess_mode="auto", seed=0)
CONVEX_TOL = 1e-3  # hull volume within this fraction of the mesh volume: one convex part
SHIPPED_PARTS_DIR = Path(__file__).with_name("convex_parts")


# ---------------------------------------------------------------- materials
@dataclass(frozen=True)
class Material:
    """Density of the solid the mesh encloses; friction against the table, the bin and
    other objects: sliding μ, torsional (m), rolling (m); and `grip` μ against the
    gripper's silicone pads (None: μ). Rolling friction stands for the soft table mat: a
    ball or a lying can stays put on the 0.2°–0.8° tilt (needs > r·sin(tilt), ~0.35 mm)."""

    density_kg_m3: float
    friction: float
    grip: float | None = None
    torsional_m: float = 0.005
    rolling_m: float = 0.002
    grip_torsional_m: float | None = None  # against the pads (None: torsional_m)

    @property
    def grip_friction(self) -> float:
        return self.friction if self.grip is None else self.grip


WOOD = Material(650.0, 0.5, grip=0.7)
MATERIALS: dict[str, Material] = {
    # toy and everyday objects (blocks of every kind are wood)
    "ball": Material(250.0, 0.7),
    "cone": Material(500.0, 0.5, grip=0.6),
    "ring": Material(500.0, 0.5, grip=0.6),
    "capsule": Material(600.0, 0.45, grip=0.6),
    "doll": Material(350.0, 0.6, grip=0.7),
    # A full 200 mm spray can (~0.39 kg), lacquered smooth: against the pads 2 μ F = 12 N
    # (2F-85, 60 N) / 14 N (AG-95, 70 N) hold its 3.8 N when it is grasped near its middle,
    # but the pads touch it along a line (little torsional friction), so grasped some 6 cm
    # or more off its centre it swings about the jaws and slides out (measured in
    # tests/test_physics.py), as the paper's cell lost its spray can.
    "long_can": Material(1000.0, 0.3, grip=0.1, grip_torsional_m=0.0005),
    "mug": Material(2300.0, 0.5, grip=0.6),  # ceramic (the mesh is the mug's walls and floor)
    "bottle": Material(1000.0, 0.4, grip=0.6),  # full
    "bowl": Material(2300.0, 0.5, grip=0.6),
    "soda_can": Material(900.0, 0.35, grip=0.5),  # full
    "snack_box": Material(250.0, 0.5, grip=0.7),
    "soap_bar": Material(1000.0, 0.35, grip=0.5),
}
# Library objects (simulators/library.py, kinds lib_NNN) by their kind's prefix: solid
# moulded plastic (PP / ABS, 900-1050 kg/m³), as toys and small parts are.
LIBRARY_MATERIAL = Material(950.0, 0.45, grip=0.6)
STATIC_FRICTION = 0.5


def material_of(kind: str) -> Material:
    if kind.startswith(LIBRARY_PREFIX):
        return LIBRARY_MATERIAL
    return MATERIALS.get(kind, WOOD)


# ---------------------------------------------------------------- mass properties
def mass_properties(vertices: np.ndarray, triangles: np.ndarray,
                    density_kg_m3: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass (3,) and inertia tensor (3, 3) about the centre of mass of the
    solid a closed, outward-oriented triangle mesh encloses (sum over the tetrahedra the
    faces span with the origin)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 × signed tetrahedron volume
    volume = det.sum() / 6.0
    if volume <= 0:
        raise ValueError("mesh encloses no volume (open or inward-facing)")
    com = (det[:, None] * (a + b + c)).sum(axis=0) / (24.0 * volume)
    # ∫ x xᵀ dV over a tetrahedron (0, a, b, c) = det/120 · (Σ v vᵀ + (Σ v)(Σ v)ᵀ)
    s = a + b + c
    second = (np.einsum("i,ij,ik->jk", det, a, a) + np.einsum("i,ij,ik->jk", det, b, b)
              + np.einsum("i,ij,ik->jk", det, c, c) + np.einsum("i,ij,ik->jk", det, s, s)) / 120.0
    mass = density_kg_m3 * volume
    C = density_kg_m3 * second - mass * np.outer(com, com)  # about the centre of mass
    inertia = np.trace(C) * np.eye(3) - C
    return float(mass), com, inertia


# ---------------------------------------------------------------- convex decomposition
def mesh_key(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """Hash of a mesh (vertices rounded to 1 nm, so last-bit differences of the trig that
    built it do not matter) and of the decomposition parameters."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(vertices, float) * 1e9).astype("<i8").tobytes())
    h.update(np.asarray(triangles).astype("<i4").tobytes())
    h.update(repr(sorted(COACD_PARAMS.items())).encode())
    return h.hexdigest()[:24]


def is_convex(vertices: np.ndarray, triangles: np.ndarray) -> bool:
    from simulators.geometry import TriMesh

    volume = signed_volume(TriMesh(vertices, triangles))
    return ConvexHull(vertices).volume <= (1.0 + CONVEX_TOL) * volume


def _user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cdrgp" / "convex_parts"


_PARTS_MEMO: dict[str, list[np.ndarray]] = {}


def _load_parts(path: Path) -> list[np.ndarray] | None:
    try:
        with np.load(path) as z:
            n = int(z["n"])
            return [np.array(z[f"p{i}"], dtype=float) for i in range(n)]
    except (OSError, KeyError, ValueError):
        return None


def _save_parts(path: Path, parts: list[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, n=len(parts), **{f"p{i}": p for i, p in enumerate(parts)})
    os.replace(tmp, path)


def decompose(vertices: np.ndarray, triangles: np.ndarray) -> list[np.ndarray]:
    """Convex parts (vertex arrays) of a non-convex closed mesh by CoACD (seeded:
    deterministic)."""
    import open3d  # noqa: F401  (coacd's libraries must load after open3d's)
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(vertices, float), np.asarray(triangles, np.int64)),
                            **COACD_PARAMS)
    return [np.asarray(v, dtype=float) for v, _ in parts]


def convex_parts(vertices: np.ndarray, triangles: np.ndarray) -> list[np.ndarray]:
    """The mesh as convex parts: itself when convex, else its CoACD decomposition, looked
    up by mesh_key in memory, in SHIPPED_PARTS_DIR, in the user cache (computed and kept
    there on a miss)."""
    if is_convex(vertices, triangles):
        return [np.asarray(vertices, dtype=float)]
    key = mesh_key(vertices, triangles)
    parts = _PARTS_MEMO.get(key)
    if parts is None:
        for folder in (SHIPPED_PARTS_DIR, _user_cache_dir()):
            parts = _load_parts(folder / f"{key}.npz")
            if parts is not None:
                break
        if parts is None:
            parts = decompose(vertices, triangles)
            try:
                _save_parts(_user_cache_dir() / f"{key}.npz", parts)
            except OSError:
                pass  # a read-only home: computed again next run
        _PARTS_MEMO[key] = parts
    return parts


def ship_convex_parts(folder: Path = SHIPPED_PARTS_DIR) -> list[str]:
    """Decompose every non-convex shape of simulators.shapes into `folder` (the library
    shipped with the package); returns the kinds written. Run after changing a shape or
    COACD_PARAMS: `python -m simulators.physics`."""
    from simulators.shapes import SHAPE_BUILDERS, make_shape

    written = []
    for kind in SHAPE_BUILDERS:
        mesh = make_shape(kind).mesh
        if is_convex(mesh.vertices, mesh.triangles):
            continue
        path = folder / f"{mesh_key(mesh.vertices, mesh.triangles)}.npz"
        if not path.exists():
            _save_parts(path, decompose(mesh.vertices, mesh.triangles))
        written.append(kind)
    return written


# ---------------------------------------------------------------- XML helpers
def _f(x: float) -> str:
    return repr(float(x))


def _v(xs) -> str:
    return " ".join(_f(x) for x in np.ravel(xs))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q


def _pose_attrs(T: np.ndarray) -> str:
    return f'pos="{_v(T[:3, 3])}" quat="{_v(_quat_wxyz(T[:3, :3]))}"'


def _T_from_q(q: np.ndarray) -> np.ndarray:
    """4×4 pose from a free joint's qpos (x, y, z, qw, qx, qy, qz)."""
    x, y, z = q[:3]
    w, a, b, c = q[3:7] / np.linalg.norm(q[3:7])
    return np.array([[1 - 2 * (b * b + c * c), 2 * (a * b - c * w), 2 * (a * c + b * w), x],
                     [2 * (a * b + c * w), 1 - 2 * (a * a + c * c), 2 * (b * c - a * w), y],
                     [2 * (a * c - b * w), 2 * (b * c + a * w), 1 - 2 * (a * a + b * b), z],
                     [0.0, 0.0, 0.0, 1.0]])


def _aabb(obj: SimObject) -> tuple[np.ndarray, np.ndarray]:
    v = obj.vertices_obj
    return 0.5 * (v.min(0) + v.max(0)), 0.5 * (v.max(0) - v.min(0))


# ---------------------------------------------------------------- the engine
@dataclass
class AttemptStats:
    """Physics cost of one grasp attempt, from its close_jaws to the next one's (lift,
    carry, release, retreat and the next approach): simulated time, steps, wall time."""

    obj_id: int | None
    reason: str
    sim_s: float = 0.0
    steps: int = 0
    wall_s: float = 0.0


@dataclass
class _Body:
    obj: SimObject
    body_id: int
    qpos_adr: int
    qvel_adr: int
    T_synced: np.ndarray
    geoms: set[int] = field(default_factory=set)


class MujocoPhysics:
    """The MuJoCo twin of one World and one gripper (module docstring). Owned by a
    SimContext (`SimContext.physics`), which calls set_tcp / advance under its lock; the
    gripper twin calls command_jaws / grasp_verdict / release."""

    def __init__(self, world: World, gripper: GripperSpec, *, settle: bool = True) -> None:
        import mujoco

        self._mj = mujoco
        self.gripper = gripper
        self.steps = 0  # physics steps taken, all told
        self.wall_s = 0.0  # wall time of advance(): stepping, contact checks, write-back
        self.mj_wall_s = 0.0  # of that, inside mj_step
        self.settle_steps = 0
        self.settle_wall_s = 0.0
        self.attempts: list[AttemptStats] = []
        self.last_reason = ""
        self.on_slip: Callable[[str], None] | None = None  # the gripper's listener
        self.held_obj_id: int | None = None
        self._sim: SimContext | None = None
        self.build_wall_s = 0.0  # building the model (decompositions from the cache)
        self._build(world)
        if settle:
            self.settle()

    # ------------------------------------------------------------ model
    def _build(self, world: World) -> None:
        t0 = time.perf_counter()
        self._compile(world)
        self.build_wall_s += time.perf_counter() - t0

    def _compile(self, world: World) -> None:
        mj = self._mj
        self.world = world
        g = self.gripper
        xml = self._xml(world)
        self.model = mj.MjModel.from_xml_string(xml)
        self.data = mj.MjData(self.model)
        m = self.model
        self._bodies: list[_Body] = []
        for obj in world.objects:
            bid = m.body(f"obj{obj.obj_id}").id
            jnt = m.body_jntadr[bid]
            b = _Body(obj, bid, int(m.jnt_qposadr[jnt]), int(m.jnt_dofadr[jnt]),
                      obj.T_base_obj.copy())
            b.geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] == bid}
            self._bodies.append(b)
        self._by_id = {b.obj.obj_id: b for b in self._bodies}
        self._geom_obj_arr = np.full(m.ngeom, -1, dtype=np.int64)  # geom -> object id
        for b in self._bodies:
            self._geom_obj_arr[sorted(b.geoms)] = b.obj.obj_id
        self._qpos_idx = np.array([np.arange(b.qpos_adr, b.qpos_adr + 7) for b in self._bodies],
                                  dtype=np.int64).reshape(-1, 7)
        self._hand = m.body("hand").id
        self._mocap = int(m.body_mocapid[m.body("tcp_target").id])
        hand_jnt = m.body_jntadr[self._hand]
        self._hand_qpos = int(m.jnt_qposadr[hand_jnt])
        self._hand_qvel = int(m.jnt_dofadr[hand_jnt])
        left, right = m.body("finger_left").id, m.body("finger_right").id
        self._left_geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] == left}
        self._right_geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] == right}
        self._geom_side = np.zeros(m.ngeom, dtype=np.int64)  # 1 left, 2 right finger, 3 palm
        self._geom_side[[i for i in range(m.ngeom) if m.geom_bodyid[i] == self._hand]] = 3
        self._geom_side[sorted(self._left_geoms)] = 1
        self._geom_side[sorted(self._right_geoms)] = 2
        self._tendon = m.tendon("jaw_travel").id
        self._actuator = m.actuator("jaws").id
        self._jaw_ctrl = -PRESS_M
        self._jaw_goal = -PRESS_M
        self._closing = False  # the jaws were last commanded to close (else to open)
        # The target sweeps the stroke and the press beyond it in close_time_s: the pads,
        # a few mm behind it, are shut (or fully open) within close_time_s.
        self._jaw_rate = (g.max_opening_m + PRESS_M) / g.close_time_s
        self.data.ctrl[self._actuator] = self._jaw_ctrl
        self._target = np.eye(4)
        self._target[:3, :3] = np.diag([1.0, -1.0, -1.0])
        self._target[:3, 3] = PARK_TCP_M
        self._tcp_known = False
        self._teleport_hand(self._target)
        self.held_obj_id = None
        self._held: set[int] = set()  # what the jaws hold: held_obj_id and any squeezed with it
        self._grasp_tcp: np.ndarray | None = None
        self._out_of_contact_s = 0.0
        self._approach_hits: list[int] = []
        self._placed: set[int] = set()
        self._attempt: AttemptStats | None = None
        self._since_check_s = 0.0
        mj.mj_forward(self.model, self.data)
        self._synced_q = self.data.qpos[self._qpos_idx].copy()  # the World's poses, as qpos

    def _xml(self, world: World) -> str:
        g = self.gripper
        sr, si = _v(CONTACT_SOLREF), _v(CONTACT_SOLIMP)
        assets, bodies = [], []
        static = [f'<geom name="floor" type="plane" size="5 5 0.1" pos="0 0 {_f(FLOOR_Z_M)}"/>']
        for s in world.static:
            T = s.T_base_obj
            if s.kind == "place_bin":
                static.append(f'<body name="bin{-s.obj_id}" {_pose_attrs(T)}>{self._bin_geoms()}</body>')
            elif s.kind in ("table", "fixture_post"):  # boxes
                centre, half = _aabb(s)
                static.append(f'<body name="{s.kind}{-s.obj_id}" {_pose_attrs(T)}><geom type="box" '
                              f'pos="{_v(centre)}" size="{_v(half)}"/></body>')
            else:
                parts = convex_parts(s.vertices_obj, s.triangles)
                geoms = []
                for j, p in enumerate(parts):
                    name = f"static{-s.obj_id}_p{j}"
                    assets.append(f'<mesh name="{name}" vertex="{_v(p)}"/>')
                    geoms.append(f'<geom type="mesh" mesh="{name}"/>')
                static.append(f'<body name="static{-s.obj_id}" {_pose_attrs(T)}>{"".join(geoms)}</body>')
        pairs, excludes = [], []
        for obj in world.objects:
            mat = material_of(obj.kind)
            mass, com, inertia = mass_properties(obj.vertices_obj, obj.triangles, mat.density_kg_m3)
            geoms = []
            for j, p in enumerate(convex_parts(obj.vertices_obj, obj.triangles)):
                name = f"obj{obj.obj_id}_p{j}"
                assets.append(f'<mesh name="{name}" vertex="{_v(p)}"/>')
                geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}" priority="1" '
                             f'condim="6" friction="{_f(mat.friction)} {_f(mat.torsional_m)} '
                             f'{_f(mat.rolling_m)}" solref="{sr}" solimp="{si}"/>')
                mu = _f(mat.grip_friction)
                pad_torsion = mat.torsional_m if mat.grip_torsional_m is None else mat.grip_torsional_m
                for pad in ("left_pad", "left_link", "right_pad", "right_link"):
                    pairs.append(f'<pair geom1="{pad}" geom2="{name}" condim="4" friction="{mu} '
                                 f'{mu} {_f(pad_torsion)} 0.0001 0.0001" solref="{sr}" '
                                 f'solimp="{si}"/>')
            excludes += [f'<exclude body1="finger_{side}" body2="obj{obj.obj_id}"/>'
                         for side in ("left", "right")]
            full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2],
                    inertia[1, 2]]
            bodies.append(f'<body name="obj{obj.obj_id}" {_pose_attrs(obj.T_base_obj)}>'
                          f'<freejoint/><inertial pos="{_v(com)}" mass="{_f(mass)}" '
                          f'fullinertia="{_v(full)}"/>{"".join(geoms)}</body>')
        # The gripper (tool frame = TCP frame: z away from the flange, jaws close along x):
        # pads at the TCP, a finger link from each pad up to the palm, whose underside is
        # finger_length_m above the fingertips.
        o, th = g.max_opening_m, g.finger_thickness_m
        hw, hd = 0.5 * g.finger_width_m, 0.5 * g.finger_depth_m
        finger_length = max(getattr(g, "finger_length_m", g.finger_depth_m + 0.02), g.finger_depth_m)
        palm_x = max(getattr(g, "palm_width_m", o + 2 * th), o + 2 * th) / 2
        palm_y = max(getattr(g, "palm_thickness_m", 2 * hw), 2 * hw) / 2
        palm_z = hd - finger_length - 0.5 * PALM_HEIGHT_M
        link = finger_length - g.finger_depth_m
        pad = (f'<geom name="{{side}}_pad" type="box" size="{_f(th / 2)} {_f(hw)} {_f(hd)}" '
               f'friction="1.0 0.005 0.0001" solref="{sr}" solimp="{si}"/>')
        link = max(link, 1e-4)  # (a zero-length link stays a sliver: the pairs name it)
        pad += (f'<geom name="{{side}}_link" type="box" pos="0 0 {_f(-hd - link / 2)}" '
                f'size="{_f(th / 2)} {_f(hw)} {_f(link / 2)}"/>')
        finger_inertia = _v([FINGER_MASS_KG * 1e-3] * 3)
        fingers = []
        for side, sign in (("left", -1.0), ("right", 1.0)):
            fingers.append(
                f'<body name="finger_{side}" pos="{_f(sign * (o / 2 + th / 2))} 0 0" gravcomp="1">'
                f'<joint name="{side}" type="slide" axis="{_f(-sign)} 0 0" range="0 {_f(o / 2)}" '
                f'armature="{_f(FINGER_ARMATURE_KG)}" damping="5"/>'
                f'<inertial pos="0 0 0" mass="{_f(FINGER_MASS_KG)}" diaginertia="{finger_inertia}"/>'
                + pad.format(side=side) + '</body>')
        kp = g.grip_force_n / 0.003  # full force 3 mm behind the ramp
        hand = (f'<body name="tcp_target" mocap="true"/>'
                f'<body name="hand" gravcomp="1">'
                f'<freejoint/><inertial pos="0 0 {_f(palm_z)}" mass="{_f(HAND_MASS_KG)}" '
                f'diaginertia="0.002 0.002 0.002"/>'
                f'<geom name="palm" type="box" pos="0 0 {_f(palm_z)}" size="{_f(palm_x)} '
                f'{_f(palm_y)} {_f(PALM_HEIGHT_M / 2)}"/>'
                + "".join(fingers) + '</body>')
        return f"""<mujoco model="cdrgp-cell">
  <compiler angle="radian" usethread="false"/>
  <option timestep="{_f(TIMESTEP_S)}" integrator="implicitfast" cone="elliptic" impratio="10"
          solver="Newton" iterations="50" tolerance="1e-10"><flag sleep="enable"/></option>
  <default><geom friction="{_f(STATIC_FRICTION)} 0.005 0.0001" condim="3"/></default>
  <asset>{"".join(assets)}</asset>
  <worldbody>{"".join(static)}{"".join(bodies)}{hand}</worldbody>
  <contact><exclude body1="finger_left" body2="finger_right"/>{"".join(excludes)}{"".join(pairs)}</contact>
  <tendon><fixed name="jaw_travel"><joint joint="left" coef="1"/><joint joint="right" coef="1"/></fixed></tendon>
  <equality>
    <weld body1="hand" body2="tcp_target" solref="0.02 1" solimp="0.9 0.95 0.001"/>
    <joint joint1="left" joint2="right" polycoef="0 1 0 0 0" solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </equality>
  <actuator>
    <position name="jaws" tendon="jaw_travel" kp="{_f(kp)}" dampratio="1"
              ctrlrange="{_f(-PRESS_M)} {_f(o + PRESS_M)}" forcelimited="true"
              forcerange="{_f(-g.grip_force_n)} {_f(g.grip_force_n)}"/>
  </actuator>
</mujoco>"""

    @staticmethod
    def _bin_geoms() -> str:
        from simulators.scenarios import BIN_HALF_SIZE_M as h, BIN_HEIGHT_M as H, BIN_WALL_M as w

        boxes = [((0, 0, w / 2), (h, h, w / 2)),
                 ((h - w / 2, 0, H / 2), (w / 2, h, H / 2)), ((-(h - w / 2), 0, H / 2), (w / 2, h, H / 2)),
                 ((0, h - w / 2, H / 2), (h, w / 2, H / 2)), ((0, -(h - w / 2), H / 2), (h, w / 2, H / 2))]
        return "".join(f'<geom type="box" pos="{_v(p)}" size="{_v(s)}"/>' for p, s in boxes)

    # ------------------------------------------------------------ attachment
    def attach(self, sim: SimContext) -> None:
        self._sim = sim

    def ensure_world(self, world: World) -> None:
        """Rebuild (and settle) when the context got a new world (a soak's refill)."""
        if world is not self.world:
            T, known = self._target.copy(), self._tcp_known
            self._build(world)
            self.settle()
            if known:  # the hand stays where the arm holds it
                self.set_tcp(T)

    # ------------------------------------------------------------ stepping
    def _teleport_hand(self, T: np.ndarray) -> None:
        d = self.data
        q = _quat_wxyz(T[:3, :3])
        d.mocap_pos[self._mocap] = T[:3, 3]
        d.mocap_quat[self._mocap] = q
        d.qpos[self._hand_qpos:self._hand_qpos + 3] = T[:3, 3]
        d.qpos[self._hand_qpos + 3:self._hand_qpos + 7] = q
        d.qvel[self._hand_qvel:self._hand_qvel + 6] = 0.0

    def set_tcp(self, T_base_tcp: np.ndarray) -> None:
        """The TCP target for the next advance; the first one places the hand there."""
        self._target = np.array(T_base_tcp, dtype=float)
        if not self._tcp_known:
            self._tcp_known = True
            self._teleport_hand(self._target)
            self._mj.mj_forward(self.model, self.data)

    def _step(self, n: int) -> None:
        t0 = time.perf_counter()
        self._mj.mj_step(self.model, self.data, nstep=n)
        self.mj_wall_s += time.perf_counter() - t0
        self.steps += n
        if self._attempt is not None:
            self._attempt.steps += n
            self._attempt.sim_s += n * TIMESTEP_S

    def advance(self, dt_s: float) -> None:
        """Step dt_s of simulated time towards the current TCP target."""
        t0 = time.perf_counter()
        self._advance(dt_s)
        dt = time.perf_counter() - t0
        self.wall_s += dt
        if self._attempt is not None:
            self._attempt.wall_s += dt

    def _advance(self, dt_s: float) -> None:
        d = self.data
        d.mocap_pos[self._mocap] = self._target[:3, 3]
        d.mocap_quat[self._mocap] = _quat_wxyz(self._target[:3, :3])
        remaining = int(round(dt_s / TIMESTEP_S))
        chunk = max(1, int(round(CHUNK_S / TIMESTEP_S)))
        while remaining > 0:
            n = min(chunk, remaining)
            self._ramp_jaws(n * TIMESTEP_S)
            self._step(n)
            remaining -= n
            self._watch(n * TIMESTEP_S)
        self.sync_world()

    def _ramp_jaws(self, dt_s: float) -> None:
        step = self._jaw_rate * dt_s
        c, goal = self._jaw_ctrl, self._jaw_goal
        self._jaw_ctrl = min(c + step, goal) if goal > c else max(c - step, goal)
        self.data.ctrl[self._actuator] = self._jaw_ctrl

    # ------------------------------------------------------------ contacts and state
    def _touching(self) -> tuple[set[int], set[int], set[int]]:
        """Objects touching the left finger, the right finger, and the palm."""
        d = self.data
        if d.ncon == 0:
            return set(), set(), set()
        g = d.contact.geom[:d.ncon]
        obj = np.concatenate([self._geom_obj_arr[g[:, 0]], self._geom_obj_arr[g[:, 1]]])
        side = np.concatenate([self._geom_side[g[:, 1]], self._geom_side[g[:, 0]]])
        hit = obj >= 0
        return tuple({int(o) for o in np.unique(obj[hit & (side == k)])} for k in (1, 2, 3))

    def jaws_stopped(self) -> bool:
        """The pads stand still (their travel slower than JAW_STILL_M_S) and press with
        the full grip force: on an object, or shut."""
        v = abs(float(self.data.ten_velocity[self._tendon]))
        force = abs(float(self.data.actuator_force[self._actuator]))
        return v < JAW_STILL_M_S and force >= 0.99 * self.gripper.grip_force_n

    def jaw_opening_m(self) -> float:
        """Distance between the pads' inner faces."""
        travel = float(self.data.ten_length[self._tendon])
        return max(0.0, self.gripper.max_opening_m - travel)

    def _hand_T(self) -> np.ndarray:
        q = self.data.qpos
        return _T_from_q(q[self._hand_qpos:self._hand_qpos + 7])

    def object_pose(self, obj_id: int) -> np.ndarray:
        b = self._by_id[obj_id]
        return _T_from_q(self.data.qpos[b.qpos_adr:b.qpos_adr + 7])

    def _at_rest(self, b: _Body) -> bool:
        v = self.data.qvel[b.qvel_adr:b.qvel_adr + 6]
        return bool(np.linalg.norm(v[:3]) < REST_LIN_M_S and np.linalg.norm(v[3:]) < REST_ANG_RAD_S)

    def all_at_rest(self) -> bool:
        return all(self._at_rest(b) for b in self._bodies if b.obj.obj_id not in self._placed)

    def sync_world(self) -> bool:
        """Write the physics poses into World where they moved more than SYNC_TOL_M /
        SYNC_TOL_RAD since last written; touch() it when any did."""
        if not self._bodies:
            return False
        q = self.data.qpos[self._qpos_idx]  # (n, 7): position, quaternion (w, x, y, z)
        s = self._synced_q
        moved = np.abs(q[:, :3] - s[:, :3]).max(axis=1) > SYNC_TOL_M
        cos_half = np.abs(np.einsum("ij,ij->i", q[:, 3:], s[:, 3:]))
        moved |= 2.0 * np.arccos(np.minimum(cos_half, 1.0)) > SYNC_TOL_RAD
        if not moved.any():
            return False
        for i in np.flatnonzero(moved):
            b = self._bodies[i]
            T = _T_from_q(q[i])
            b.T_synced = T
            b.obj.T_base_obj = T
            s[i] = q[i]
        self.world.touch()
        return True

    # ------------------------------------------------------------ settling
    def settle(self, max_s: float = SETTLE_MAX_S) -> float:
        """Step with the hand parked until every object has rested SETTLE_REST_S (a stack
        that would topple, topples), at most max_s; write the poses back. Returns the
        simulated seconds it took."""
        t0, steps0 = time.perf_counter(), self.steps
        rest_s, t = 0.0, 0.0
        while t < max_s:
            self._step(int(round(CHUNK_S / TIMESTEP_S)))
            t += CHUNK_S
            rest_s = rest_s + CHUNK_S if self.all_at_rest() else 0.0
            if rest_s >= SETTLE_REST_S:
                break
        self.settle_steps += self.steps - steps0
        self.settle_wall_s += time.perf_counter() - t0
        self.sync_world()
        self._update_table_flags()
        return t

    def _update_table_flags(self) -> None:
        """on_table of every object neither held nor placed: False once it fell off the
        table or is in the bin (placed once it rests there), True again when it rolls or
        bounces out of the bin onto the table (the camera twin renders only objects on the
        table: a can that rolled out of the bin was invisible). Touches the world when a
        flag changed."""
        changed = False
        for b in self._bodies:
            oid = b.obj.obj_id
            if oid == self.held_obj_id or oid in self._placed:
                continue
            centre = self._centre(b)
            on_table = bool(centre[2] > self.world.table_height_at(centre[0], centre[1])
                            - OFF_TABLE_DROP_M and not self._in_place_region(centre))
            changed |= on_table != b.obj.on_table
            b.obj.on_table = on_table
        if changed:
            self.world.touch()

    def _centre(self, b: _Body) -> np.ndarray:
        """Centre of mass, base frame."""
        T = self.object_pose(b.obj.obj_id)
        return T[:3, :3] @ self._com(b) + T[:3, 3]

    # ------------------------------------------------------------ watching (every chunk)
    def _watch(self, dt_s: float) -> None:
        if not self._closing and self.held_obj_id is None:  # open: approaching
            left, right, palm = self._touching()
            for oid in sorted(left | right | palm):
                if oid not in self._approach_hits:
                    self._approach_hits.append(oid)
        if self.held_obj_id is not None and self._closing:  # held, jaws closed on it
            left, right, _ = self._touching()
            # Still held while both fingers press on the held objects (one, or a few
            # squeezed together); a slip shows as a finger losing its contact.
            if left & self._held and right & self._held:
                self._out_of_contact_s = 0.0
            else:
                self._out_of_contact_s += dt_s
                if self._out_of_contact_s >= SLIP_CONFIRM_S:
                    self._slipped(self.held_obj_id)
        self._since_check_s += dt_s
        if self._since_check_s >= 0.05:
            self._since_check_s = 0.0
            self._check_placed()
            self._update_table_flags()

    def _slipped(self, obj_id: int) -> None:
        self.held_obj_id, self._held = None, set()
        self._out_of_contact_s = 0.0
        tcp = self._target[:3, 3]
        near = self._grasp_tcp is not None and np.linalg.norm(tcp[:2] - self._grasp_tcp[:2]) < 0.01
        phase = "lifting" if near else "carrying"
        self.last_reason = f"object {obj_id} slipped out of the jaws while {phase}"
        self._by_id[obj_id].obj.on_table = True
        if self._attempt is not None:
            self._attempt.reason = self.last_reason
        sim = self._sim
        if sim is not None and sim.held_obj_id == obj_id:
            sim.held_obj_id = None
        self.world.touch()
        if self.on_slip is not None:
            self.on_slip(self.last_reason)

    def _in_place_region(self, p: np.ndarray) -> bool:
        sim = self._sim
        if sim is None or sim.place_region_min_m is None or sim.place_region_max_m is None:
            return False
        return bool(np.all((p >= sim.place_region_min_m) & (p <= sim.place_region_max_m)))

    def _check_placed(self) -> list[int]:
        """Objects that came to rest in the bin (touching no finger) since the last check:
        placed, off the table, counted in SimContext.objects_placed."""
        left, right, palm = self._touching()
        in_hand = left | right | palm
        placed = []
        for b in self._bodies:
            oid = b.obj.obj_id
            if (oid in self._placed or oid == self.held_obj_id or oid in in_hand
                    or not self._at_rest(b)):
                continue
            if self._in_place_region(self._centre(b)):
                self._placed.add(oid)
                b.obj.on_table = False
                placed.append(oid)
                if self._sim is not None:
                    self._sim.objects_placed += 1
        if placed:
            self.world.touch()
        return placed

    def _com(self, b: _Body) -> np.ndarray:
        return np.array(self.model.body_ipos[b.body_id])

    # ------------------------------------------------------------ gripper commands
    def command_jaws(self, close: bool, opening_m: float | None = None) -> None:
        """Start closing, or opening to `opening_m` (None: fully, pressing on the stop; a
        pre-shape's opening, which may be narrower than now: the servo holds it): the jaw
        target ramps over the stroke at its speed."""
        o = self.gripper.max_opening_m
        travel = float(self.data.ten_length[self._tendon])  # the ramp starts where the pads are
        self._closing = close
        if close:
            self._jaw_ctrl = max(self._jaw_ctrl, min(travel, o))
            self._jaw_goal = o + PRESS_M
            self._attempt = AttemptStats(None, "")
            self.attempts.append(self._attempt)
            return
        if opening_m is None:
            self._jaw_ctrl = min(self._jaw_ctrl, max(travel, 0.0))
            self._jaw_goal = -PRESS_M
        else:
            self._jaw_ctrl = min(max(travel, 0.0), o)
            self._jaw_goal = o - opening_m
        self._approach_hits = []  # a new approach: forget what the fingers hit before

    def grasp_verdict(self) -> tuple[int | None, float, str]:
        """After closing: (caught object or None, jaw opening, reason). Caught: the pads
        stopped on objects, both pads on the same one, or on a few squeezed together
        (the one nearest the TCP is named), at an opening >= min_width_m."""
        width = self.jaw_opening_m()
        left, right, palm = self._touching()
        hits = list(self._approach_hits)
        tgt = self._target
        lag = float((tgt[:3, 3] - self._hand_T()[:3, 3]) @ tgt[:3, 2])  # short along tool z
        obj_id: int | None = None
        if width >= self.gripper.min_width_m and left and right:
            between = sorted(left & right)
            if between:
                obj_id = between[0]
                reason = f"caught object {obj_id}, {width:.3f} m wide"
                if len(between) > 1:
                    reason += f" (with {', '.join(map(str, between[1:]))} between the jaws)"
            else:
                group = sorted(left | right, key=lambda o: (self._distance_to_tcp(o), o))
                obj_id = group[0]
                reason = (f"caught objects {', '.join(map(str, sorted(group)))} squeezed "
                          f"together, {width:.3f} m wide")
            others = [o for o in hits if o not in left | right]
            if others:
                reason += f"; hit object {others[0]} on the way down"
            self._held = left | right
        elif lag > BLOCKED_LAG_M and hits:
            reason = f"jaws blocked by object {hits[0]} (hit on the way down)"
        elif width >= self.gripper.min_width_m:
            stuck = sorted(left | right | palm)
            reason = (f"jaws blocked by object {stuck[0]} at {width:.3f} m" if stuck else
                      f"jaws stopped at {width:.3f} m on nothing")
        elif hits:
            reason = f"closed on nothing (pushed object {hits[0]} away)"
        else:
            reason = "closed on nothing"
        if obj_id is not None:
            self.held_obj_id = obj_id
            self._grasp_tcp = tgt[:3, 3].copy()
            self._out_of_contact_s = 0.0
            self._by_id[obj_id].obj.on_table = False
            self.world.touch()
        self.last_reason = reason
        if self._attempt is not None:
            self._attempt.obj_id, self._attempt.reason = obj_id, reason
        return obj_id, width, reason

    def _distance_to_tcp(self, obj_id: int) -> float:
        b = self._by_id[obj_id]
        T = self.object_pose(obj_id)
        return float(np.linalg.norm(T[:3, :3] @ self._com(b) + T[:3, 3] - self._target[:3, 3]))

    def release(self, sim: SimContext) -> str | None:
        """After opening: let what the jaws held come to rest (simulated time, through
        sim.advance, at most RELEASE_MAX_S), then say where it went."""
        held, group = self.held_obj_id, self._held
        self.held_obj_id, self._held = None, set()
        if held is None:
            return None
        bodies = [self._by_id[o] for o in sorted(group | {held})]
        self._advance_until_rest(sim, lambda: all(self._at_rest(b) for b in bodies), RELEASE_MAX_S)
        self._check_placed()
        self._update_table_flags()
        b = self._by_id[held]
        if held in self._placed:
            self.last_reason = f"placed object {held} in the bin"
        elif self._in_place_region(self._centre(b)):  # counted once it rests
            self.last_reason = f"released object {held} into the bin, still moving"
        else:
            where = "onto the table" if b.obj.on_table else "off the table"
            self.last_reason = f"dropped object {held} {where}"
        self.world.touch()
        if self._attempt is not None and self._attempt.obj_id == held:
            self._attempt.reason = self.last_reason
        return self.last_reason

    def come_to_rest(self, sim: SimContext, max_s: float) -> float:
        """After a run: simulated time passes (through sim.advance) until nothing moves
        for SETTLE_REST_S, at most max_s, so that an object still rolling in the bin when
        the cell finished counts once it rests there (MuJoCo, System I scenario 4 seed 0
        with a 280 mm bin: the long can). Returns the seconds it took."""
        waited = self._advance_until_rest(sim, self.all_at_rest, max_s)
        self._check_placed()
        return waited

    @staticmethod
    def _advance_until_rest(sim: SimContext, at_rest: Callable[[], bool], max_s: float) -> float:
        """sim.advance in RELEASE_CHUNK_S steps until at_rest() held for SETTLE_REST_S, at
        most max_s; the simulated seconds it took."""
        waited = rest = 0.0
        while waited < max_s and rest < SETTLE_REST_S:
            sim.advance(RELEASE_CHUNK_S)
            waited += RELEASE_CHUNK_S
            rest = rest + RELEASE_CHUNK_S if at_rest() else 0.0
        return waited

    # ------------------------------------------------------------ report
    def counters(self) -> dict:
        """What the physics cost so far: `steps` (settling included), `wall_s` (advance():
        stepping, contact checks, write-back; settling not included), `mj_step_wall_s`
        (inside mj_step, settling included), `build_wall_s`, `settle_steps` /
        `settle_wall_s`, and per grasp attempt (AttemptStats) wall ms, steps, outcome."""
        per = [a.wall_s * 1e3 for a in self.attempts]
        return {"steps": self.steps, "wall_s": round(self.wall_s, 4),
                "mj_step_wall_s": round(self.mj_wall_s, 4),
                "build_wall_s": round(self.build_wall_s, 4),
                "settle_steps": self.settle_steps, "settle_wall_s": round(self.settle_wall_s, 4),
                "timestep_s": TIMESTEP_S, "attempts": len(self.attempts),
                "attempt_wall_ms_mean": round(float(np.mean(per)), 2) if per else None,
                "attempt_wall_ms_max": round(float(np.max(per)), 2) if per else None,
                "attempt_wall_ms": [round(ms, 1) for ms in per],
                "attempt_steps": [a.steps for a in self.attempts],
                "outcomes": [a.reason for a in self.attempts]}


if __name__ == "__main__":
    print("convex parts shipped for:", ", ".join(ship_convex_parts()))
