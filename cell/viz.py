"""Rerun visualisation of the cell (`--viz`, `--viz-connect`, `--viz-save`; the optional
`viz` extra, PyPI `rerun-sdk`).

Nothing here imports rerun until a recording is opened, so a cell without the flags never
loads it. `CellViz` is an observer: `cell.runner.run_cell` hands it each finished cycle
(`on_cycle`) and the controller once it exists (`on_started`, to follow its state
changes); it reads what the controller kept of the cycle and never changes it.

Entity paths (base frame, metres; README "Looking inside a running cell"):

    world                      z up
    world/camera               T_base_cam
    world/camera/image         pinhole with the frame's intrinsics
    world/camera/image/depth   depth image (mm, 0 = no return)
    world/camera/image/rgb     colour image (JPEG)
    world/cloud                the frame's points inside the pick area
    world/instances/points     each instance's points in its colour (the top-view PNG's)
    world/instances/centres    C_i labelled with id and SC
    world/grasps/candidates    every candidate planned: the line between the open jaws at
                               TCP height; refused ones grey with the planner's reason
    world/grasps/chosen        the chosen grasp's two pads (boxes) at the grasp width
    world/tcp/planned          the approach planned in `selecting` (transit, descend)
    world/tcp/executed         every move the arm completed in the cycle
    world/arm                  the link and gripper capsules at the measured joints
    cell/state                 each state change (text) and cell/state_index (scalar)
    cell/outcome               the cycle's outcome and reason
    timings/<name>             perception_ms, planning_ms, grasp_ms, wall_s, sim_s

Timelines: `cycle` (or `frame` for `cell detect`), `sim_time` (the twins' clock) and
`wall_time` (seconds since the recording began). `cell eval segmentation|table` record each
scene on its own (`scene` timeline, its world seed): world/cloud, world/ground_truth (the
objects' points, coloured and class-id'd by object) and world/instances/<method>/points and
/centres for every method evaluated.
"""

from __future__ import annotations

import logging
import math
import re
import sysconfig
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from cell.machine import State
from cell.report import PALETTE, jaw_marks
from cell.wiring import gripper_geometry_of
from hal.errors import DeviceError
from perception.baseline import crop_to_box
from perception.grasp_planner import GraspPlan, GripperGeometry, reason_text

if TYPE_CHECKING:
    from cell.controller import CellController, CycleRecord
    from cell.detect import Detection, FrameDetector
    from hal.base import Frame
    from motion.robot import RobotModel
    from motion.types import JointTrajectory
    from perception.types import GraspCandidate, Instance, PointCloud

INSTALL_HINT = "--viz needs the viz extra: pip install -e '.[viz]'"
STATES = list(State)
REFUSED_RGBA = (150, 150, 150, 90)  # dimmed: refused candidates
ARM_RGB, GRIPPER_RGB = (170, 170, 175), (60, 60, 65)
# world/cloud keeps every n-th point of the pick area so that at most this many remain:
# an AiNSTEC frame has ~850 k there (10 MB a cycle); the depth image holds them all.
MAX_CLOUD_POINTS = 100_000
FLUSH_TIMEOUT_S = 15.0  # at the end, for a viewer that is slow to take the last cycles

log = logging.getLogger("cell")


class VizUnavailable(RuntimeError):
    """The viz flags were given but rerun-sdk is not installed."""


def _rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise VizUnavailable(INSTALL_HINT) from None
    return rerun


@dataclass(frozen=True)
class VizTarget:
    """Where recordings go (any combination): a viewer spawned here, a viewer already
    running at `connect` (rerun+http://HOST:PORT/proxy), an .rrd file. Plain data, so a
    worker process can open its own recording from it."""

    spawn: bool = False
    connect: str | None = None
    save: Path | None = None

    @classmethod
    def from_args(cls, args) -> VizTarget | None:
        """The target of `--viz` / `--viz-connect` / `--viz-save` (None: none given);
        VizUnavailable when one is given and rerun is missing, before anything starts."""
        target = cls(bool(args.viz), args.viz_connect,
                     Path(args.viz_save) if args.viz_save else None)
        if target == cls():
            return None
        _rerun()
        return target

    def per_run(self, name: str) -> VizTarget:
        """One recording of several (an evaluation's episodes): its own file FILE-<name>.rrd."""
        if self.save is None:
            return self
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")
        return replace(self, save=self.save.with_name(f"{self.save.stem}-{slug}{self.save.suffix}"))


@dataclass
class _StateChange:
    perf_s: float  # time.perf_counter() at the change
    sim_s: float | None
    cycle: int
    state: State


class CellViz:
    """One Rerun recording of a cell run (or of `cell detect`'s frames)."""

    def __init__(self, target: VizTarget, recording: str, timeline: str = "cycle") -> None:
        rr = self.rr = _rerun()
        # a fresh recording id per run: the viewer would merge runs that share one
        self.stream = rr.RecordingStream("cdrgp")
        sinks = []
        if target.spawn:  # a viewer listening on the default gRPC port (or the one there)
            # the extra's viewer sits next to this interpreter: a venv's bin may not be on PATH
            exe = Path(sysconfig.get_path("scripts")) / "rerun"
            rr.spawn(connect=False, recording=self.stream,
                     executable_path=str(exe) if exe.exists() else None)
            sinks.append(rr.GrpcSink())
        if target.connect:
            sinks.append(rr.GrpcSink(target.connect))
        if target.save is not None:
            target.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(target.save)))
        self.stream.set_sinks(*sinks, default_blueprint=_layout(rr.blueprint, timeline))
        self.stream.send_recording_name(recording)
        self.t0 = time.perf_counter()
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # Listeners run under the controller's lock, in whichever thread changed it:
        # they only note the change; the run-loop thread logs it with the next cycle.
        self._changes: list[_StateChange] = []
        self._last_state: State | None = None

    def close(self) -> None:
        self._log_states()  # the run's end (done, fault, ...) came after its last cycle
        try:
            self.stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:  # a viewer that cannot be reached: the run itself is fine
            log.warning("the Rerun recording did not reach the viewer: %s", exc)
        self.stream.disconnect()  # finishes the .rrd file

    # ------------------------------------------------------------------ time
    def _at(self, timeline: str, index: int, perf_s: float, sim_s: float | None) -> None:
        """Set the time of what is logged next; perf_s: a time.perf_counter() reading."""
        s = self.stream
        s.set_time(timeline, sequence=index)
        s.set_time("wall_time", duration=perf_s - self.t0)
        if sim_s is not None:
            s.set_time("sim_time", duration=sim_s)

    # ------------------------------------------------------------------ the cell
    def watch(self, ctl: CellController, server: object = None) -> None:
        """`run_cell(on_started=...)`: follow the controller's state changes."""
        sim = ctl.dev.sim

        def changed() -> None:
            if ctl.state is not self._last_state:
                self._last_state = ctl.state
                self._changes.append(_StateChange(time.perf_counter(),
                                                  None if sim is None else sim.sim_time_s,
                                                  ctl.cycle, ctl.state))

        changed()
        ctl.listeners.append(changed)

    def _log_states(self) -> None:
        rr = self.rr
        while self._changes:
            ch = self._changes.pop(0)  # atomic: a listener may append meanwhile
            self._at("cycle", ch.cycle, ch.perf_s, ch.sim_s)
            level = "ERROR" if ch.state in (State.fault, State.estopped) else "INFO"
            self.stream.log("cell/state", rr.TextLog(ch.state.value, level=level))
            self.stream.log("cell/state_index", rr.Scalars(float(STATES.index(ch.state))))

    def on_cycle(self, rec: CycleRecord, ctl: CellController) -> None:
        """`run_cell(on_cycle=...)`: log the finished cycle at its start."""
        try:
            self._log_cycle(rec, ctl)
        except Exception:  # runs in the controller's step: a viewer must never fault the cell
            log.exception("logging cycle %d to Rerun failed", rec.cycle)

    def _log_cycle(self, rec: CycleRecord, ctl: CellController) -> None:
        rr, emit = self.rr, self.stream.log
        self._log_states()
        self._at("cycle", rec.cycle, rec.wall_start_s, rec.sim_start_s)
        if ctl.cloud is not None:  # else a carry after an e-stop: nothing new was seen
            self.log_scene(ctl.frame, ctl.T_base_cam, ctl.cloud, ctl.instances,
                           ctl.pick_area.min_m, ctl.pick_area.max_m)
        chosen = ctl.grasp if rec.chosen is not None else None
        self.log_grasps(ctl.plans, ctl.instances, chosen,
                        gripper_geometry_of(ctl.cfg, ctl.dev.gripper.can_preshape))
        model = ctl.dev.model
        emit("world/tcp/planned", self._tcp_strips(model, ctl.approach_plan if chosen else []))
        emit("world/tcp/executed", self._tcp_strips(model, ctl.executed))
        try:
            emit("world/arm", self._arm(model, ctl.dev.arm.get_joint_positions()))
        except DeviceError:  # a lost link is the cell's to report (its fault), not the viewer's
            pass
        level = "INFO" if rec.outcome in ("placed", "done") else "WARN"
        emit("cell/outcome", rr.TextLog(f"cycle {rec.cycle}: {rec.outcome}"
                                        + (f": {rec.reason}" if rec.reason else ""), level=level))
        for name in ("perception_ms", "planning_ms", "grasp_ms", "wall_s", "sim_s"):
            value = getattr(rec, name)
            if value is not None:
                emit(f"timings/{name}", rr.Scalars(float(value)))

    # ------------------------------------------------------------------ cell detect
    def on_frame(self, index: int, frame: Frame, fd: FrameDetector, d: Detection) -> None:
        """`detect_recording(on_frame=...)`: one recorded frame, on the `frame` timeline."""
        self._at("frame", index, time.perf_counter(), None)
        self.log_scene(frame, fd.T_base_cam, d.cloud, d.instances, fd.area.min_m, fd.area.max_m)
        self.log_grasps([] if d.plan is None else [d.plan], d.instances, d.grasp, fd.geometry)

    # ------------------------------------------------------------------ pieces
    def log_scene(self, frame: Frame, T_base_cam: np.ndarray, cloud: PointCloud,
                  instances: list[Instance], area_min: np.ndarray, area_max: np.ndarray) -> None:
        """The camera posed by the T_base_cam the cloud was deprojected with."""
        rr, emit = self.rr, self.stream.log
        T, k = np.asarray(T_base_cam, dtype=float), frame.intrinsics
        emit("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        emit("world/camera/image", rr.Pinhole(image_from_camera=frame.K,
                                              resolution=[k.width_px, k.height_px]))
        # millimetres in 16 bits: half the size of float metres, finer than the viewer shows
        depth_mm = np.round(np.nan_to_num(frame.depth_m) * 1e3).clip(0, 65535).astype(np.uint16)
        emit("world/camera/image/depth", rr.DepthImage(depth_mm, meter=1000.0))
        if frame.color is not None:
            emit("world/camera/image/rgb", rr.Image(frame.color).compress(jpeg_quality=85))
        p = cloud.p_base
        inside = crop_to_box(p, area_min, area_max)
        inside = inside[::max(1, math.ceil(len(inside) / MAX_CLOUD_POINTS))]
        emit("world/cloud", rr.Points3D(p[inside], colors=None if cloud.rgb is None
                                        else cloud.rgb[inside], radii=0.001))
        self._log_instances("world/instances", p, instances)

    def _log_instances(self, path: str, p: np.ndarray, instances: list[Instance]) -> None:
        """`path`/points (each instance in its colour) and `path`/centres (C_i, id and SC)."""
        rr, emit = self.rr, self.stream.log
        colours = list(_colours(instances).values())
        idx = [inst.point_idx for inst in instances]
        emit(f"{path}/points", rr.Points3D(
            p[np.concatenate(idx)] if idx else np.zeros((0, 3)), radii=0.0015,
            colors=np.repeat(colours, [len(i) for i in idx], axis=0) if idx else None))
        emit(f"{path}/centres", rr.Points3D(
            [inst.center_base for inst in instances], colors=colours or None, radii=0.004,
            labels=[f"{inst.instance_id}: SC {inst.score:.2f}" for inst in instances]))

    def log_eval_scene(self, seed: int, cloud: PointCloud, gt: np.ndarray,
                       found: dict[str, list[Instance]]) -> None:
        """One scene of `cell eval segmentation|table` on the `scene` timeline (its world
        seed): the labelled cloud, its objects in their ground-truth colours, and per
        method what it found (world/instances/<method>)."""
        rr, emit = self.rr, self.stream.log
        self._at("scene", seed, time.perf_counter(), None)
        p = cloud.p_base
        emit("world/cloud", rr.Points3D(p, colors=cloud.rgb, radii=0.001))
        obj = np.flatnonzero(gt >= 0)
        emit("world/ground_truth", rr.Points3D(
            p[obj], radii=0.0015, colors=np.array(PALETTE)[gt[obj] % len(PALETTE)],
            class_ids=gt[obj]))
        for method, instances in found.items():
            self._log_instances(f"world/instances/{method}", p, instances)

    def log_grasps(self, plans: list[GraspPlan], instances: list[Instance],
                   chosen: GraspCandidate | None, gripper: GripperGeometry) -> None:
        """Every candidate of `plans` (feasible ones in their instance's colour) and the
        chosen grasp's pads."""
        rr, emit = self.rr, self.stream.log
        colour_of = _colours(instances)
        strips, colours, labels = [], [], []
        for plan in plans:
            for g in (p.grasps for p in plan.plans if p.grasps is not None):
                for i in range(len(g)):
                    T = g.T_base_tcp(i, gripper.finger_depth_m)
                    half = 0.5 * (g.preshape[i] if g.rim[i] else gripper.opening_m)
                    strips.append([T[:3, 3] - half * T[:3, 0], T[:3, 3] + half * T[:3, 0]])
                    if g.feasible[i]:
                        colours.append(colour_of[g.instance_id])
                        labels.append(f"{g.instance_id}: feasible, quality {g.quality[i]:.2f}")
                    else:
                        colours.append(REFUSED_RGBA)
                        labels.append(f"{g.instance_id}: {reason_text(g, i)}")
        # the reasons show on hover: hundreds of labels would hide the scene
        emit("world/grasps/candidates", rr.LineStrips3D(strips, colors=colours or None,
                                                        labels=labels or None, show_labels=False,
                                                        radii=0.0005))
        if chosen is None:
            emit("world/grasps/chosen", rr.Boxes3D(half_sizes=np.zeros((0, 3))))
            return
        R = np.asarray(chosen.T_base_tcp, dtype=float)[:3, :3]
        # jaw_marks: each jaw's inner face (the jaw at -x, then +x of the tool); the pad's
        # centre lies half its thickness further out
        inner = jaw_marks(chosen).mean(axis=1)
        centres = inner + 0.5 * gripper.finger_thickness_m * np.outer([-1.0, 1.0], R[:, 0])
        half = 0.5 * np.array([gripper.finger_thickness_m, gripper.finger_width_m,
                               gripper.finger_depth_m])
        emit("world/grasps/chosen", rr.Boxes3D(
            centers=centres, half_sizes=[half, half], colors=[(255, 255, 255)] * 2,
            quaternions=[Rotation.from_matrix(R).as_quat()] * 2, fill_mode="solid",
            labels=[f"instance {chosen.instance_id}, width {chosen.width_m * 1e3:.0f} mm", ""]))

    def _tcp_strips(self, model: RobotModel, segments: list[JointTrajectory]) -> Any:
        strips = [np.array([model.fk(q)[:3, 3] for q in seg.q_rad]) for seg in segments]
        return self.rr.LineStrips3D(strips, labels=[seg.label for seg in segments] or None,
                                    radii=0.002)

    def _arm(self, model: RobotModel, q: np.ndarray) -> Any:
        """The capsules the camera twin renders and the view check uses (capsule_arrays)."""
        p0, p1, radius = model.capsule_arrays(q)
        d = p1 - p0
        length = np.linalg.norm(d, axis=1)
        u = d / np.maximum(length, 1e-12)[:, None]
        # A capsule runs along its local +z: the half-way quaternion (x, y, z, w) turns +z
        # onto u; a capsule pointing straight down turns by π about x.
        quat = np.column_stack([-u[:, 1], u[:, 0], np.zeros(len(u)), 1.0 + u[:, 2]])
        quat[quat[:, 3] < 1e-9] = [1.0, 0.0, 0.0, 0.0]
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        colours = [GRIPPER_RGB if name.startswith("gripper") else ARM_RGB
                   for name in model.capsule_names]
        return self.rr.Capsules3D(lengths=length, radii=radius, translations=p0,
                                  quaternions=quat, colors=colours, fill_mode="solid")


def _colours(instances: list[Instance]) -> dict[int, tuple[int, int, int]]:
    """Instance id → its colour, in list order as the top-view PNGs colour them."""
    return {inst.instance_id: PALETTE[k % len(PALETTE)] for k, inst in enumerate(instances)}


def _layout(rrb: Any, timeline: str) -> Any:
    """The viewer's default layout: the cell in 3D, the camera image, timings, the state log.
    The 3D view leaves out the depth image (the viewer would back-project all its pixels
    again: world/cloud holds them)."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="cell (base frame)",
                              contents=["+ world/**", "- world/camera/image/depth"]),
            rrb.Vertical(
                rrb.Horizontal(*(rrb.Spatial2DView(origin="world/camera/image", name=name,
                                                   contents=f"world/camera/image/{name}")
                                 for name in ("rgb", "depth"))),
                rrb.Horizontal(*(rrb.TimeSeriesView(origin="timings", name=f"timings ({unit})",
                                                    contents=[f"timings/{n}_{unit}" for n in names])
                                 for unit, names in (("ms", ("perception", "planning", "grasp")),
                                                     ("s", ("wall", "sim"))))),
                rrb.TextLogView(origin="cell", name="state and outcomes")),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline=timeline, state="collapsed"), collapse_panels=True)


@contextmanager
def recording(target: VizTarget | None, name: str,
              timeline: str = "cycle") -> Iterator[CellViz | None]:
    """A CellViz recording to `target` (None without one), closed when the block ends."""
    if target is None:
        yield None
        return
    viz = CellViz(target, name, timeline)
    try:
        yield viz
    finally:
        viz.close()


@contextmanager
def observe(target: VizTarget | None, name: str) -> Iterator[dict]:
    """`run_cell` keyword arguments that record the run to `target` (none without one):
    `with observe(target, name) as hooks: run_cell(..., **hooks)`."""
    with recording(target, name) as viz:
        yield {} if viz is None else {"on_cycle": viz.on_cycle, "on_started": viz.watch}
