"""Parallel-jaw gripper twin: decides from geometry whether closing the jaws catches an object.

Frames: at the TCP (middle of the finger pads) tool z points away from the flange (down
for a top-down grasp) and the jaws close along tool x. Each pad is a box
finger_thickness_m (x) × finger_width_m (y) × finger_depth_m (z) centred at tool z = 0,
its inner face at x = ±opening/2.

Grasp outcome (`judge_grasp`), checked on seeded surface samples of every object on the
table (simulators.geometry.surface_samples, ~2 mm spacing):
  * the fingertips must be above the table plane;
  * the pads' path down (their box extended SWEEP_HEIGHT_M up along tool −z) must not
    meet any object, the target included (a target wider than the opening is reported
    as too wide);
  * exactly one object must touch the pads: of the objects between them, each pad stops
    on the outermost one on its side (an object narrower across the jaws than another,
    like a support hidden under the object on it, touches neither); its extent across the
    jaws within the pad slab (|y| ≤ width/2, |z| ≤ depth/2) between spec.min_width_m and
    the opening. Effect (System I scenario 2, seeds 0–4, with the planner's pads reaching
    below a stacked object's lowest seen point): 85.7 → 100 % success, the MuJoCo figure;
  * its surface centroid must be near the TCP: across the jaws within CENTRE_TOLERANCE of
    its width, along the jaws within half the pad width (else it twists out);
  * slippery objects (the long can) are caught, but slide out of the jaws once the
    lift has carried them SLIP_LIFT_M up: they fall back onto the table and the jaws
    shut, which the cell sees as a closed width after lifting.
`last_reason` says why a grasp missed (the cell logs it). `preshape(width)` sets the
opening the jaws close from (travel over the stroke between, no grasp judged); the rules
above are a straddling grasp's, so a rim pinch (one pad in a bowl's hollow) is refused as
wider than the opening: the whole bowl lies across the jaws' line.

Closing takes the share of close_time_s for the stroke the jaws travel before they stop
(on the object, or shut), as the Modbus drivers wait for the gripper's "stopped" status.
With physics (`SimContext.physics`, sim.physics: mujoco) none of these rules apply: closing
drives the MuJoCo pads against their force limit until they press with the full force and
stand still (read every JAW_POLL_S, at most close_time_s), `caught` means they
stopped on an object touching both pads at a width >= min_width_m, lifting and carrying
hold (or lose) it by friction, and opening drops it where physics takes it (placed once it
rests in the bin); a pre-shape sends the jaw servo to that opening. `last_reason` then
tells what physics did, e.g. "caught object 2, 0.041 m wide", "object 3 slipped out of
the jaws while lifting", "jaws blocked by object 1 (hit on the way down)", "closed on
nothing".
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from hal.base import GripResult, Gripper
from hal.errors import DeviceFault, DeviceTimeout
from hal.options import TwinOptions
from hal.registry import register
from hal.specs import GripperSpec
from simulators.context import SimContext
from simulators.geometry import TriMesh, surface_samples
from simulators.world import SimObject, World

SWEEP_HEIGHT_M = 0.30  # length of the pads' approach path that must be free of objects
CENTRE_TOLERANCE = 0.30  # centroid offset across the jaws, as a fraction of the width
PAD_CONTACT_M = 0.002  # an object within this of a pad's stop touches it (pad compliance)
SLIP_LIFT_M = 0.02  # a slippery object slides out once lifted this far
JAW_POLL_S = 0.02  # closing with physics: how often the jaws' "stopped" status is read
GRIPPER_FAULTS = ("fault", "timeout")  # SimGripper.inject_fault kinds


@dataclass(frozen=True)
class GraspVerdict:
    obj_id: int | None  # the caught object, None for a miss
    width_m: float  # jaw opening after closing (0 when nothing is held)
    reason: str


def surface_centroid(obj: SimObject) -> np.ndarray:
    """Area-weighted mean of the triangle centroids, base frame (independent of how
    finely the mesh is tessellated)."""
    v = obj.vertices_base()
    a, b, c = (v[obj.triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return (area[:, None] * (a + b + c) / 3.0).sum(axis=0) / area.sum()


def _samples_tcp(obj: SimObject, T_base_tcp: np.ndarray) -> np.ndarray:
    p_base = surface_samples(TriMesh(obj.vertices_base(), obj.triangles))
    return (p_base - T_base_tcp[:3, 3]) @ T_base_tcp[:3, :3]


def _touching_pads(between: list[SimObject], extents: dict[int, tuple[float, float]]
                   ) -> list[SimObject]:
    """Of the objects between the pads, those a pad stops on: each pad closes to the
    outermost point on its side, so an object narrower than another across the jaws (a
    support hidden under the object on it) touches neither pad and is not held."""
    if len(between) < 2:
        return between
    lo = min(extents[o.obj_id][0] for o in between)
    hi = max(extents[o.obj_id][1] for o in between)
    return [o for o in between if extents[o.obj_id][0] <= lo + PAD_CONTACT_M
            or extents[o.obj_id][1] >= hi - PAD_CONTACT_M]


def judge_grasp(T_base_tcp: np.ndarray, opening_m: float, spec: GripperSpec,
                world: World) -> GraspVerdict:
    """What closing the jaws from `opening_m` at `T_base_tcp` catches (module docstring)."""
    half_o, th = 0.5 * opening_m, spec.finger_thickness_m
    half_w, half_d = 0.5 * spec.finger_width_m, 0.5 * spec.finger_depth_m
    R, t = T_base_tcp[:3, :3], T_base_tcp[:3, 3]

    tips_tcp = np.array([[sx * x, sy * half_w, half_d] for sx in (-1, 1)
                         for x in (half_o, half_o + th) for sy in (-1, 1)])
    tips_base = tips_tcp @ R.T + t
    if any(z < world.table_height_at(x, y) for x, y, z in tips_base):
        return GraspVerdict(None, 0.0, "finger below the table")

    between, hit, widths, extents = [], [], {}, {}
    for obj in world.objects_on_table():
        q = _samples_tcp(obj, T_base_tcp)
        ax = np.abs(q[:, 0])
        in_slab = (np.abs(q[:, 1]) <= half_w) & (np.abs(q[:, 2]) <= half_d)
        in_path = ((ax > half_o) & (ax < half_o + th) & (np.abs(q[:, 1]) <= half_w)
                   & (q[:, 2] <= half_d) & (q[:, 2] >= -half_d - SWEEP_HEIGHT_M))
        if np.any(in_slab & (ax <= half_o)):
            between.append(obj)
            widths[obj.obj_id] = float(np.ptp(q[in_slab, 0]))
            extents[obj.obj_id] = (float(q[in_slab, 0].min()), float(q[in_slab, 0].max()))
        if np.any(in_path):
            hit.append(obj)
    between = _touching_pads(between, extents)

    for obj in between:
        if widths[obj.obj_id] > opening_m:
            return GraspVerdict(None, 0.0, f"object {obj.obj_id} is {widths[obj.obj_id]:.3f} m "
                                           f"across the jaws, opening {opening_m:.3f} m")
    if hit:
        return GraspVerdict(None, 0.0, f"finger hits object {hit[0].obj_id}")
    if not between:
        return GraspVerdict(None, 0.0, "no object between the jaws")
    if len(between) > 1:
        ids = ", ".join(str(o.obj_id) for o in between)
        return GraspVerdict(None, 0.0, f"objects {ids} are all between the jaws")

    obj = between[0]
    width = widths[obj.obj_id]
    if width < spec.min_width_m:
        return GraspVerdict(None, 0.0, f"object {obj.obj_id} is only {width:.4f} m across the "
                                       f"jaws (min {spec.min_width_m:.4f} m)")
    c_tcp = (surface_centroid(obj) - t) @ R
    if abs(c_tcp[0]) > CENTRE_TOLERANCE * width:
        return GraspVerdict(None, 0.0, f"object {obj.obj_id} is off-centre: centroid "
                                       f"{c_tcp[0]:+.3f} m across the jaws (max "
                                       f"{CENTRE_TOLERANCE * width:.3f} m)")
    if abs(c_tcp[1]) > half_w:
        return GraspVerdict(None, 0.0, f"object {obj.obj_id} is off-centre: centroid "
                                       f"{c_tcp[1]:+.3f} m along the jaws (max {half_w:.3f} m)")
    return GraspVerdict(obj.obj_id, width, f"caught object {obj.obj_id}, {width:.3f} m wide")


@register("gripper", "sim")
class SimGripper(Gripper):
    """Gripper twin on a SimContext. `options` are the real driver's options (serial port,
    Modbus unit); the twin has no use for them."""

    Options = TwinOptions
    PRESHAPE = True

    def __init__(self, spec: GripperSpec, options: dict, sim: SimContext) -> None:
        super().__init__()
        self.spec = spec
        self.options = dict(options)
        self.sim = sim
        self._opening_m = spec.max_opening_m
        self.last_reason = ""
        self._fault_lock = threading.Lock()
        self.injected_fault: str | None = None  # fails the next open / close (inject_fault)

    @property
    def max_opening_m(self) -> float:
        return self.spec.max_opening_m

    def _connect(self, timeout_s: float) -> None:
        """Nothing to open: the twin lives in the same process as the SimContext."""

    def _close(self) -> None:
        """Nothing to release."""

    def width_m(self) -> float:
        self._require_connected()
        physics = self.sim.physics
        if physics is not None:
            with self.sim.lock:
                return physics.jaw_opening_m()
        return self._opening_m

    def inject_fault(self, kind: str) -> None:
        """Test hook: the next open() or close_jaws() fails before the jaws move (`fault`:
        DeviceFault code 4, as a Modbus "server device failure" reply; `timeout`:
        DeviceTimeout, no reply). One call only; `injected_fault` is None again after it."""
        if kind not in GRIPPER_FAULTS:
            raise ValueError(f"gripper fault must be one of {', '.join(GRIPPER_FAULTS)}, "
                             f"got {kind!r}")
        with self._fault_lock:
            self.injected_fault = kind

    def _raise_injected(self) -> None:
        with self._fault_lock:
            fault, self.injected_fault = self.injected_fault, None
        if fault == "fault":
            raise DeviceFault("gripper reports a device failure (injected fault)", code=4)
        if fault == "timeout":
            raise DeviceTimeout("gripper did not answer (injected fault)")

    def open(self, timeout_s: float = 3.0) -> None:
        """Open fully; a held object is placed when its centroid is inside the place bin
        region, otherwise it drops straight down onto the table."""
        self._require_connected()
        self._raise_injected()
        self._open_to(self.spec.max_opening_m, timeout_s)

    def _preshape(self, width_m: float, timeout_s: float) -> None:
        """To an opening of `width_m`; no grasp is judged (nothing is between the jaws
        before a grasp). A held object is let go as by open() when `width_m` is wider than
        it, and kept (the jaws stay on it) when not."""
        self._raise_injected()
        if self.sim.held_obj_id is not None and width_m <= self.width_m():
            return
        self._open_to(width_m, timeout_s)

    def _open_to(self, width_m: float, timeout_s: float) -> None:
        physics = self.sim.physics
        # The jaws travel the stroke between (a gripper already there answers at once).
        opening = min(self._opening_m, self.spec.max_opening_m)
        stroke = abs(width_m - opening) / self.spec.max_opening_m
        if physics is not None:
            return self._open_physics(physics, timeout_s, stroke, width_m)
        self._travel(timeout_s, stroke)
        with self.sim.lock:
            if self.sim.held_obj_id is not None:
                self._release(self.sim.world.get(self.sim.held_obj_id))
            self._opening_m = width_m

    def close_jaws(self, timeout_s: float = 3.0) -> GripResult:
        self._require_connected()
        self._raise_injected()
        physics = self.sim.physics
        if physics is not None:
            return self._close_physics(physics, timeout_s)
        with self.sim.lock:
            if self.sim.held_obj_id is not None:  # already closed on it: nothing changes
                return GripResult(caught=True, width_m=self._opening_m)
            verdict = judge_grasp(self.sim.T_base_tcp, self._opening_m, self.spec,
                                  self.sim.world)
        # The jaws travel until they stop: on the object, or shut (a real gripper reports
        # "stopped" then: the Modbus drivers wait for that, not for the full stroke).
        self._travel(timeout_s, (self._opening_m - verdict.width_m) / self.spec.max_opening_m)
        with self.sim.lock:
            self.last_reason = verdict.reason
            self._opening_m = verdict.width_m
            if verdict.obj_id is None:
                return GripResult(caught=False, width_m=0.0)
            obj = self.sim.world.get(verdict.obj_id)
            self.sim.held_obj_id = obj.obj_id
            self.sim.T_tcp_held = np.linalg.inv(self.sim.T_base_tcp) @ obj.T_base_obj
            obj.on_table = False  # the camera twin renders it as the held object
            if obj.slippery:
                self.sim.slip_above_z_m = float(self.sim.T_base_tcp[2, 3]) + SLIP_LIFT_M
                self.sim.on_slip = self._slip
            self.sim.world.touch()
            return GripResult(caught=True, width_m=verdict.width_m)

    def _slip(self) -> None:
        """Called by the SimContext (lock held) when a slippery held object slides out."""
        obj = self.sim.world.get(self.sim.held_obj_id)
        self._release(obj)
        self._opening_m = 0.0
        self.last_reason = f"object {obj.obj_id} is slippery and slid out of the jaws while lifting"


    # ------------------------------------------------------------ physics mode
    def _close_physics(self, physics, timeout_s: float) -> GripResult:
        with self.sim.lock:
            if self.sim.held_obj_id is not None:  # already closed on it: nothing changes
                return GripResult(caught=True, width_m=physics.jaw_opening_m())
            physics.command_jaws(close=True)
        self._travel_until_stopped(physics, timeout_s)
        with self.sim.lock:
            obj_id, width, reason = physics.grasp_verdict()
            self.last_reason = reason
            self._opening_m = width if obj_id is not None else 0.0
            if obj_id is None:
                return GripResult(caught=False, width_m=0.0)
            self.sim.held_obj_id, self.sim.T_tcp_held = obj_id, None  # physics carries it
            physics.on_slip = self._physics_slip
            return GripResult(caught=True, width_m=width)

    def _physics_slip(self, reason: str) -> None:
        """Called by the physics engine (SimContext lock held) when the held object is lost."""
        self.last_reason = reason
        self._opening_m = 0.0

    def _open_physics(self, physics, timeout_s: float, stroke: float, width_m: float) -> None:
        with self.sim.lock:
            full = width_m >= self.spec.max_opening_m
            physics.command_jaws(close=False, opening_m=None if full else width_m)
        self._travel(timeout_s, stroke)
        with self.sim.lock:
            reason = physics.release(self.sim)
            if reason is not None:
                self.last_reason = reason
            self.sim.held_obj_id = None
            self._opening_m = width_m

    def _travel(self, timeout_s: float, stroke: float = 1.0) -> None:
        """Jaw travel over `stroke` (share of the full stroke) takes that share of
        close_time_s of simulated time, / speed_factor of wall time; raises DeviceTimeout
        (after waiting timeout_s) when that is longer."""
        sim_s = self.spec.close_time_s * stroke
        wall_s = 0.0 if math.isinf(self.sim.speed_factor) else sim_s / self.sim.speed_factor
        if wall_s > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            self.sim.advance(max(timeout_s, 0.0) * self.sim.speed_factor)
            raise DeviceTimeout(f"jaws need {wall_s:.3f} s to travel, timeout {timeout_s:.3f} s")
        time.sleep(wall_s)
        self.sim.advance(sim_s)

    def _travel_until_stopped(self, physics, timeout_s: float) -> None:
        """Closing with physics: JAW_POLL_S at a time until the pads press with the full
        grip force and no longer move (the gripper's "stopped" status), at most the full
        stroke's close_time_s."""
        if not math.isinf(self.sim.speed_factor) and \
                self.spec.close_time_s / self.sim.speed_factor > timeout_s:
            self._travel(timeout_s)  # the full stroke would outlast the timeout: raises
        left = self.spec.close_time_s
        while left > 1e-9:
            step = min(JAW_POLL_S, left)
            self._travel(timeout_s, step / self.spec.close_time_s)
            left -= step
            with self.sim.lock:
                if physics.jaws_stopped():
                    return

    def _release(self, obj: SimObject) -> None:
        sim = self.sim
        sim.held_obj_id, sim.T_tcp_held = None, None
        sim.slip_above_z_m, sim.on_slip = None, None
        c = surface_centroid(obj)
        in_bin = (sim.place_region_min_m is not None and sim.place_region_max_m is not None
                  and bool(np.all((c >= sim.place_region_min_m) & (c <= sim.place_region_max_m))))
        if in_bin:
            sim.objects_placed += 1
            self.last_reason = f"placed object {obj.obj_id} in the bin"
        else:
            # Straight down until the lowest vertex touches the table; objects below are
            # ignored (a release outside the bin only happens after a failed place).
            v = obj.vertices_base()
            gap = min(z - sim.world.table_height_at(x, y) for x, y, z in v)
            T = obj.T_base_obj.copy()
            T[2, 3] -= gap
            obj.T_base_obj = T
            obj.on_table = True
            self.last_reason = f"dropped object {obj.obj_id} onto the table"
        sim.world.touch()
