"""The cell controller: runs paper Alg. 1 on real or simulated devices.

The run loop is the only place that drives a cycle. Each active state has one action that
does one step and returns the name of the trigger to fire next; the state machine
(cell/machine.py) decides where that leads. A device or planning error stops the arm and
routes to `fault`, which only an operator `reset` leaves.

Operator commands (`command()`) come from other threads (the HTTP control plane, a
signal handler). Machine state and the command flags are guarded by one condition
variable; the run loop holds it only to read or fire a transition, never while a step
runs, so a command is answered at once. `estop` counts itself, then calls the arm
driver's emergency_stop() from the caller's thread before touching the lock: the move
ends within the driver's own reaction time and the step that ran it finds the state
changed, fires nothing and closes its cycle record as `estopped`. A `reset` that an
e-stop overtakes is refused (the driver's ReleaseGuard keeps the controller latched).
`pause` and `stop` are requests the run loop honours at its next safe point.

Any other exception in a step is an internal error: the arm is stopped and the cell goes
to `fault` with "internal error: ..." (the trace in cell.log). An object still held
after an e-stop or fault is carried to the bin when the cell starts again, before the
next capture: nothing opens the gripper over the table.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cell.config import SystemConfig
from cell.machine import ACTIVE, PAUSABLE, State, attach_machine
from cell.place import carry_over_z, may_hold_unseen, place_pose, tool_down_pose
from cell.prefetch import Prefetch, Prefetched
from cell.wiring import Devices, T_base_cam_of, gripper_geometry_of, pick_area_of
from hal.base import ArmState, Frame
from hal.errors import DeviceError, DeviceFault
from motion.clearance import SceneObstacles
from motion.errors import MotionError
from motion.ik import solve_ik
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointTrajectory
from motion.visibility import ViewVolume
from perception.deproject import frame_to_cloud
from perception.errors import PerceptionError
from perception.grasp_planner import (FailedGrasp, GraspPlan, GripperGeometry, plan_grasps,
                                      observed_scene)
from perception.scoring import grasp_order, nothing_to_grasp
from perception.types import (Detector, GraspCandidate, Instance, PerceptionParams, PointCloud,
                              SceneCloud)

log = logging.getLogger("cell")


# The held object, for the overlapped capture: a sphere around the TCP as far as its seen
# points reach plus this, for its unseen side and for sliding or swinging in the jaws
# (MuJoCo, System I scenario 4 seed 0: the 200 mm can, 0.10 m reach, showed at the edge of
# the pick area in the carry's frame with no margin).
HELD_MARGIN_M = 0.04
# Transits (joint moves to above the object) keep the arm and open gripper this far from
# the observed scene, or go over it this high above its highest point (motion.clearance).
TRANSIT_CLEARANCE_M = 0.01
TRANSIT_OVER_M = 0.05


def pregrasp_pose(grasp: GraspCandidate, approach_height_m: float) -> np.ndarray:
    """T_base_tcp above the grasp, `approach_height_m` over the object's top, from which
    the arm comes straight down the tool axis."""
    T = grasp.T_base_tcp.copy()
    T[2, 3] = grasp.top_z_m + approach_height_m
    return T


@dataclass
class Spot:
    """A place on the table where grasps keep failing (paper-free safeguard)."""

    xy_m: np.ndarray
    failures: int = 0
    given_up: bool = False


@dataclass
class CycleRecord:
    cycle: int
    wall_start_s: float
    sim_start_s: float | None
    n_instances: int = 0
    scores: list[float] = field(default_factory=list)
    chosen: int | None = None
    grasp: dict | None = None
    outcome: str = ""
    reason: str = ""
    perception_ms: float = 0.0
    planning_ms: float = 0.0  # grasp planning (grasp_ms) + IK and trajectories
    grasp_ms: float = 0.0  # grasp planning on the observed scene (perception.grasp_planner)
    # Instances with SC >= C_theta that were not chosen, each with why (and its candidates
    # per reason); grasp candidates that motion planning refused.
    rejected: list[dict] = field(default_factory=list)
    # The frame was captured while the arm carried the previous object to the bin.
    overlapped: bool = False
    wall_s: float = 0.0
    sim_s: float | None = None

    def as_json(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("wall_start_s", "sim_start_s")}


class CommandRefused(Exception):
    """An operator command that is invalid in the current state (HTTP 409, CLI exit 3)."""

    def __init__(self, command: str, state: State, detail: str = ""):
        self.command, self.state = command, state
        super().__init__(f"{command} refused in state {state.value}" + (f": {detail}" if detail else ""))


COMMANDS = ("start", "stop", "pause", "resume", "estop", "reset")
REST = (State.idle, State.done, State.fault, State.estopped)


class CellController:
    """Model of the cell state machine. `run()` drives it (in one thread) until done,
    fault, e-stop or a stop; with `wait` it idles between runs until `request_exit()`.
    `command()` and `status()` may be called from any thread."""

    state: State

    def __init__(self, cfg: SystemConfig, devices: Devices, detector: Detector,
                 on_cycle: Callable[[CycleRecord, "CellController"], None] | None = None):
        self.cfg = cfg
        self.dev = devices
        self.detector = detector
        self.on_cycle = on_cycle
        self.pick_area = pick_area_of(cfg)
        self.T_base_cam = T_base_cam_of(cfg)
        self.limits = devices.model.spec.limits
        self.paused_from: State | None = None
        self.cycle = 0
        self.attempts = 0
        self.objects_picked = 0
        self.spots: list[Spot] = []
        self.failed_grasps: list[FailedGrasp] = []  # not proposed again (grasp_planner)
        self.fault_reason = ""
        self.end_reason = ""
        self.records: list[CycleRecord] = []
        self.transitions_log: list[tuple[float, str, str, str]] = []
        # Called (under the state lock: keep them short, never blocking) on every change
        # an operator screen shows: transitions, finished cycles, command requests.
        self.listeners: list[Callable[[], None]] = []
        # operator command state, guarded by _cv
        self._cv = threading.Condition(threading.RLock())
        self.cycling = False  # a `start` is in effect: homing leads into the cycle
        self.stop_requested = False
        self.pause_requested = False
        self.wait = False
        self.max_cycles = cfg.system.cell.max_cycles
        self._cycles_this_start = 0
        self._stop_cause = "stopped"
        self._exit_requested = False
        self._running = False  # run() is driving the machine: start and reset need it
        self._resetting = False
        self._estop_count_lock = threading.Lock()
        self._estops = 0  # e-stops begun; counted before the driver call, read by reset
        # Why the open cycle record ended when an operator e-stop overtook its step.
        self._overtaken: tuple[str, str] | None = None
        self.holding = False  # the gripper holds an object that is not yet in the bin
        # per-cycle working data (run-loop thread only)
        self.rec: CycleRecord | None = None
        self.frame: Frame | None = None
        self.cloud: PointCloud | None = None
        self.instances: list[Instance] = []
        self.grasp: GraspCandidate | None = None
        self.approach_plan: list[JointTrajectory] = []
        # This cycle's grasp plans (every candidate and why it was refused) and the moves
        # the arm completed: kept for an on_cycle observer (cell.viz), not read here.
        self.plans: list[GraspPlan] = []
        self.executed: list[JointTrajectory] = []
        self.held_radius_m = 0.0  # how far the chosen object reaches from the TCP
        # the overlapped capture of the next frame (cell.prefetch), and its result
        self.view = ViewVolume(self.T_base_cam, self.pick_area.min_m, self.pick_area.max_m)
        self._prefetch: Prefetch | None = None
        self._prefetched: Prefetched | None = None
        attach_machine(self)
        self._actions = {
            State.homing: self._home,
            State.capturing: self._capture,
            State.detecting: self._detect,
            State.selecting: self._select,
            State.approaching: self._approach,
            State.grasping: self._grasp,
            State.lifting: self._lift,
            State.placing: self._place,
            State.retreating: self._retreat,
        }

    # ------------------------------------------------------------ machine callbacks
    def on_transition(self, event) -> None:
        src, dst = event.transition.source, event.transition.dest
        self.transitions_log.append((time.time(), event.event.name, src, dst))
        log.info("transition %s: %s -> %s", event.event.name, src, dst)
        if self.state in REST:  # requests made for the run that just ended lapse with it
            self.stop_requested = self.pause_requested = False
        self._changed()

    def remember_paused_from(self, event) -> None:
        self.paused_from = self.state

    def _changed(self) -> None:
        for listener in self.listeners:
            listener()

    # ------------------------------------------------------------ operator commands
    def command(self, name: str) -> dict:
        """Apply an operator command now; raise CommandRefused when it is invalid in the
        current state. Returns the status after it."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
        if name == "estop":
            self._estop()
        elif name == "reset":
            self._reset()
        else:
            with self._cv:
                getattr(self, f"_cmd_{name}")()
                self._changed()
                self._cv.notify_all()
        return self.status()

    def _refuse(self, command: str, detail: str = "") -> CommandRefused:
        return CommandRefused(command, self.state, detail)

    def _cmd_start(self) -> None:
        if self.state not in (State.idle, State.done) or not self._running:
            raise self._refuse("start", "start needs idle or done" if self._running else
                               "the run has ended")
        self.cycling = True
        self._cycles_this_start = 0
        self.end_reason = ""
        self.trigger("start")

    def _cmd_stop(self) -> None:
        if self.state in (State.idle, State.done):
            return  # already at rest: nothing to finish
        if self.state in (State.fault, State.estopped):
            raise self._refuse("stop", "nothing runs; `reset` clears it")
        self.stop_requested, self.pause_requested = True, False
        if self.state is State.paused:  # finish the interrupted cycle, then stop
            self.trigger("resume")

    def _cmd_pause(self) -> None:
        if self.state not in ACTIVE or not self.cycling:
            raise self._refuse("pause", "already paused" if self.state is State.paused else
                               "no cycle is running")
        self.pause_requested = True

    def _cmd_resume(self) -> None:
        if self.state is State.paused:
            self.trigger("resume")
        elif self.state in ACTIVE and self.pause_requested:
            self.pause_requested = False  # the pause had not been reached yet: cancel it
        else:
            raise self._refuse("resume", "nothing is paused")

    def _estop(self) -> None:
        with self._estop_count_lock:  # before the driver call: a reset running now sees it
            self._estops += 1
        problem = ""
        try:  # first, and without waiting for the lock: the driver stops the arm now
            self.dev.arm.emergency_stop()
        except DeviceError as exc:
            problem = f"; the arm driver's emergency stop failed: {type(exc).__name__}: {exc}"
            log.error("emergency stop failed: %s", exc)
        with self._cv:
            self.cycling = False
            if self.state is not State.estopped:
                self.fault_reason = "emergency stop by the operator" + problem
                self._overtaken = ("estopped", self.fault_reason)
                self.trigger("estop")
            self._changed()
            self._cv.notify_all()

    def _reset(self) -> None:
        with self._cv:
            if self.state not in (State.fault, State.estopped) or self._resetting or not self._running:
                raise self._refuse("reset", "a reset is already running" if self._resetting else
                                   "only fault or estopped can be reset" if self._running else
                                   "the run has ended")
            self._resetting, estops = True, self._estops
        try:
            self._confirm_devices_healthy()
        except DeviceError as exc:
            with self._cv:
                self._resetting = False
            raise self._refuse("reset", f"not healthy: {exc}") from exc
        with self._cv:
            self._resetting = False
            if self._estops != estops or self.state not in (State.fault, State.estopped):
                raise self._refuse("reset", "an e-stop arrived during the reset")
            self.fault_reason = self.end_reason = ""
            self.cycling = False
            self.trigger("reset")  # -> homing -> idle
            self._cv.notify_all()

    def _confirm_devices_healthy(self) -> None:
        """The arm cleared and healthy, then a latched gripper fault cleared, unless the
        jaws may still hold an object: re-activating a gripper opens them."""
        arm = self.dev.arm
        arm.clear_fault(timeout_s=self.cfg.system.cell.move_timeout_s)
        st = arm.get_status()
        if st.state in (ArmState.FAULT, ArmState.ESTOP):
            raise DeviceFault(f"the driver still reports {st.state.value}: {st.message}", st.error_code)
        gripper = self.dev.gripper
        if not gripper.faulted:
            return
        if self.holding and not self._jaws_empty():
            raise DeviceFault("the gripper is faulted while it holds an object, and clearing it "
                              "opens the jaws: take the object out by hand, then reset again")
        self.holding = False
        gripper.clear_fault(timeout_s=self.cfg.system.cell.move_timeout_s)

    def _jaws_empty(self) -> bool:
        try:
            return self.dev.gripper.width_m() < self.cfg.gripper.min_width_m
        except DeviceError:  # cannot tell: assume the object is still there
            return False

    def request_exit(self) -> None:
        """End `run()` at the next rest state: a running cycle is finished first (as by
        `stop`); idle, done, fault or estopped end it at once."""
        with self._cv:
            self._exit_requested = True
            if self.state in ACTIVE or self.state is State.paused:
                self._cmd_stop()
            self._changed()
            self._cv.notify_all()

    def status(self, with_arm: bool = True) -> dict:
        """What an operator screen shows; safe from any thread. `with_arm` adds the arm's
        readings (a driver call)."""
        with self._cv:
            out = {
                "state": self.state.value,
                "cycle": self.cycle,
                "objects_picked": self.objects_picked,
                "attempts": self.attempts,
                "success_rate": round(self.objects_picked / self.attempts, 4) if self.attempts else None,
                "end_reason": self.fault_reason or self.end_reason,
                "pending": [n for n, on in (("stop", self.stop_requested),
                                            ("pause", self.pause_requested)) if on],
                "paused_from": self.paused_from.value if self.state is State.paused else None,
                "wait": self.wait,
                "running": self._running,
                "system": self.cfg.system.name,
                "sim": self.dev.sim is not None,
                "holding": self.holding,
            }
        if with_arm:
            out["arm"] = self.arm_status()
        return out

    def arm_status(self) -> dict | None:
        try:
            st = self.dev.arm.get_status()
            q = self.dev.arm.get_joint_positions()
        except DeviceError:  # not connected (yet) or the link is down: nothing to show
            return None
        return {"state": st.state.value, "message": st.message,
                "joint_positions_rad": [round(float(v), 6) for v in q],
                "joint_velocity_rad_s": [round(float(v), 6) for v in st.joint_velocity_rad_s]}

    # ------------------------------------------------------------ run loop
    def run(self, max_cycles: int, wait: bool = False) -> str:
        """Cycle until done / fault / e-stop / a stop / max_cycles cycles after a start.
        Without `wait` the run starts at once and returns its end ("done", "fault",
        "estopped", "stopped", "max_cycles"); with `wait` it idles for operator commands
        between runs and returns only after request_exit()."""
        with self._cv:
            self.max_cycles, self.wait, self._running = max_cycles, wait, True
            if not wait and self.state in (State.idle, State.done):  # not after an early e-stop
                self._cmd_start()
        while True:
            with self._cv:
                state = self._next_step()
                if state is None:
                    self._drop_prefetch()
                    self._running = False
                    self._changed()
                    return self._end_name()
                if state is State.capturing:
                    self._cycles_this_start += 1
                interrupted = self._interruption()
            if interrupted is not None:  # an e-stop ended this cycle, between or during steps
                self._close_record(*interrupted)
                continue
            if state is State.capturing:
                self._begin_cycle()
            try:
                trigger = self._actions[state]()
                if trigger in ("retreated", "nothing_left"):
                    self._finish_cycle()
            except (DeviceError, MotionError, PerceptionError) as exc:
                self._to_fault(state, f"{state.value}: {type(exc).__name__}: {exc}")
                continue
            except Exception as exc:  # a bug or an unforeseen input: stop the arm, keep the run
                log.exception("internal error while %s", state.value)
                self._to_fault(state, f"internal error: {state.value}: {type(exc).__name__}: {exc}")
                continue
            with self._cv:
                if self.state is state:  # else an operator e-stop overtook this step
                    self.trigger(trigger)

    def _interruption(self) -> tuple[str, str] | None:
        """Under the lock: (outcome, reason) for an open cycle record that an e-stop
        ended (even when a reset has followed it), else None."""
        if self.rec is None:
            return None
        if self._overtaken is not None:
            return self._overtaken
        if self.state not in ACTIVE and self.state is not State.paused:
            return self.state.value, self.fault_reason
        return None

    def _next_step(self) -> State | None:
        """Under the lock: honour pending requests at a safe point, wait while at rest;
        return the state to act in, or None when the run is over."""
        while True:
            state = self.state
            if self._interruption() is not None:
                return state
            if state in PAUSABLE and self.pause_requested:
                self.pause_requested = False
                self.trigger("pause")
                continue
            if state is State.capturing and (self.stop_requested or
                                             self._cycles_this_start >= self.max_cycles):
                self._stop_cause = "stopped" if self.stop_requested else "max_cycles"
                if not self.stop_requested:
                    self.end_reason = f"stopped after max_cycles={self.max_cycles}"
                self.cycling = False
                self.trigger("stopped")
                continue
            if state in ACTIVE:
                return state
            if state is not State.paused and (self._exit_requested or not self.wait):
                return None
            self._cv.wait()

    def _end_name(self) -> str:
        return self._stop_cause if self.state is State.idle else self.state.value

    def _to_fault(self, state: State, reason: str) -> None:
        try:
            self.dev.arm.stop()
        except DeviceError as exc:  # the arm may be the faulty device; keep the first reason
            log.error("stop after fault failed: %s", exc)
        with self._cv:
            if self.state is not state:  # an e-stop ended the step: not a fault of its own
                log.info("%s ended by %s: %s", state.value, self.state.value, reason)
                return
            self.fault_reason = reason
            self.cycling = False
            self.trigger("fail")
        log.error("fault: %s", reason)
        self._close_record("fault", reason)

    def _close_record(self, outcome: str, reason: str) -> None:
        """End the open cycle record after an e-stop or fault. Recording must not take
        the fault path down with it: a failure here is logged, not raised."""
        with self._cv:
            self._overtaken = None
        self._drop_prefetch()  # a frame from before the stop: the scene may change meanwhile
        if self.rec is not None:
            self.rec.outcome, self.rec.reason = outcome, reason
            try:
                self._finish_cycle()
            except Exception:
                log.exception("recording cycle %d failed", self.cycle)

    def _sim_time(self) -> float | None:
        return None if self.dev.sim is None else self.dev.sim.sim_time_s

    def _begin_cycle(self) -> None:
        self.cycle += 1
        with self._cv:  # an e-stop before this cycle began does not end it
            self._overtaken = None
            self.rec = CycleRecord(self.cycle, time.perf_counter(), self._sim_time())
        self.plans, self.executed = [], []

    def _finish_cycle(self) -> None:
        rec = self.rec
        if rec is None:
            return
        rec.wall_s = round(time.perf_counter() - rec.wall_start_s, 4)
        rec.planning_ms = round(rec.planning_ms, 2)
        if rec.sim_start_s is not None:
            rec.sim_s = round(self._sim_time() - rec.sim_start_s, 4)
        self.records.append(rec)
        self.rec = None
        if self.on_cycle is not None:
            self.on_cycle(rec, self)
        with self._cv:
            self._changed()

    # ------------------------------------------------------------ motion helpers
    def _timed_plan(self, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            if self.rec is not None:
                self.rec.planning_ms += (time.perf_counter() - t0) * 1e3

    def _joint_move(self, q_goal: np.ndarray, label: str) -> JointTrajectory:
        q_now = self.dev.arm.get_joint_positions()
        return self._timed_plan(plan_joint_move, q_now, np.asarray(q_goal), self.limits, label=label)

    def _linear_move(self, q_start: np.ndarray, T_goal: np.ndarray, label: str) -> JointTrajectory:
        return self._timed_plan(plan_linear_move, self.dev.model, q_start, T_goal, self.limits,
                                self.cfg.system.motion.linear_speed_m_s, label=label)

    def _ik(self, T_goal: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
        return self._timed_plan(solve_ik, self.dev.model, T_goal, q_seed)

    def _execute(self, segments: list[JointTrajectory]) -> None:
        timeout = self.cfg.system.cell.move_timeout_s
        for seg in segments:
            result = self.dev.arm.execute(seg, timeout_s=timeout)
            if not result.completed:
                raise DeviceError(f"move '{seg.label}' was interrupted")
            self.executed.append(seg)

    # ------------------------------------------------------------ spots
    def _spot_of(self, center: np.ndarray) -> Spot | None:
        r = self.cfg.system.cell.spot_radius_m
        for spot in self.spots:
            if np.linalg.norm(spot.xy_m - center[:2]) <= r:
                return spot
        return None

    def _record_failure(self, center: np.ndarray, reason: str, give_up_now: bool = False) -> None:
        spot = self._spot_of(center)
        if spot is None:
            spot = Spot(np.asarray(center[:2], dtype=float))
            self.spots.append(spot)
        spot.failures += 1
        if self.grasp is not None and not give_up_now:  # a grasp that was tried and failed
            T = self.grasp.T_base_tcp
            self.failed_grasps.append(FailedGrasp((float(T[0, 3]), float(T[1, 3])),
                                                  float(self.grasp.yaw_rad)))
        limit = self.cfg.system.cell.max_attempts_per_spot
        if (give_up_now or spot.failures >= limit) and not spot.given_up:
            spot.given_up = True
            log.warning("giving up the spot at x=%.3f y=%.3f m after %d failure(s): %s",
                        spot.xy_m[0], spot.xy_m[1], spot.failures, reason)

    def given_up_spots(self) -> list[Spot]:
        return [s for s in self.spots if s.given_up]

    # ------------------------------------------------------------ state actions
    def _home(self) -> str:
        self._drop_prefetch()  # after a reset or a stop: the scene may have changed since
        self._execute([self._joint_move(self.dev.model.spec.home_rad, "home")])
        if self.holding and self.dev.gripper.width_m() < self.cfg.gripper.min_width_m:
            log.warning("the object held at the e-stop or fault is no longer in the gripper")
            self.holding = False
        if self.holding and self.cycling:  # -> placing (cell.machine): to the bin first
            self._begin_cycle()
            self.rec.reason = "carried the object held since the e-stop or fault to the bin"
            self.cloud, self.instances = None, []  # this cycle saw nothing new
        elif self.holding:
            log.warning("the gripper holds an object: `start` carries it to the bin first")
        return "homed"

    def _capture(self) -> str:
        """The frame the prefetch took during the carry, when there is one; else a capture
        now (the arm is home, out of the camera's view)."""
        pre = self._take_prefetch()
        if pre is not None and pre.frame is None:
            raise pre.error  # the camera failed during the carry: a fault, as here
        if pre is not None:
            self.frame, self._prefetched, self.rec.overlapped = pre.frame, pre, True
            if self.dev.sim is not None and pre.ready_sim_s is not None:
                self.dev.sim.wait_until(pre.ready_sim_s)  # perception may outlast the return
            return "captured"
        self.frame = self.dev.camera.capture(timeout_s=5.0)
        self._spend(self.cfg.camera.capture_time_s)
        return "captured"

    def _perceive(self, f: Frame) -> tuple[PointCloud, list[Instance], float]:
        """Frame → base-frame cloud (eq. 3) → instances with SC (eq. 5); and the ms it took."""
        t0 = time.perf_counter()
        k = f.intrinsics  # a frame whose size disagrees with its intrinsics is refused
        P = self.cfg.system.perception
        cloud = frame_to_cloud(f.depth_m, f.K, self.T_base_cam, f.color,
                               size_px=(k.width_px, k.height_px),
                               veil_angle_deg=P.veil_angle_deg, veil_min_jump_m=P.veil_min_jump_m)
        instances = self.detector.detect(cloud, self.pick_area.min_m, self.pick_area.max_m)
        return cloud, instances, (time.perf_counter() - t0) * 1e3

    def _detect(self) -> str:
        pre, self._prefetched = self._prefetched, None
        if pre is not None and pre.error is not None:
            raise pre.error  # perception of the overlapped frame failed: as it would here
        if pre is not None:
            self.cloud, self.instances, ms = pre.cloud, pre.instances, pre.perception_ms
        else:
            self.cloud, self.instances, ms = self._perceive(self.frame)
            self._spend(self._compute_s("perception", ms / 1e3))
        self.rec.perception_ms = round(ms, 2)
        self.rec.n_instances = len(self.instances)
        self.rec.scores = [round(float(i.score), 4) for i in self.instances]
        return "detected"

    def _spend(self, seconds: float) -> None:
        """The cell's compute time passes on the twins' simulated clock (a real cell waits
        for it at home); nothing to do on hardware, whose clock is the wall."""
        if self.dev.sim is not None:
            self.dev.sim.advance(seconds)

    def _compute_s(self, kind: str, measured_s: float) -> float:
        """Simulated seconds of perception or planning: the system file's sim.<kind>_time_s,
        or what was measured when that is null (cell.config.SimCfg)."""
        fixed = getattr(self.cfg.system.sim, f"{kind}_time_s")
        return measured_s if fixed is None else fixed

    # ------------------------------------------------------------ overlapped capture
    def _start_prefetch(self, carry: JointTrajectory, held_radius_m: float) -> None:
        if not self.cfg.system.cell.overlap_capture or self.stop_requested:
            return
        self._prefetch = Prefetch(self.dev.arm, self.dev.camera, self.dev.model, self.view,
                                  carry, held_radius_m, self._perceive, self.dev.sim,
                                  capture_time_s=self.cfg.camera.capture_time_s,
                                  timeout_s=self.cfg.system.cell.move_timeout_s,
                                  perception_time_s=self.cfg.system.sim.perception_time_s).start()

    def _take_prefetch(self) -> Prefetched | None:
        pre, self._prefetch = self._prefetch, None
        if pre is None:
            return None
        result = pre.take(timeout_s=self.cfg.system.cell.move_timeout_s)
        if result is None:
            log.info("capturing at home instead of during the carry: %s", pre.why_not)
        return result

    def _drop_prefetch(self, keep_failure: bool = False) -> None:
        """Cancel the overlapped capture; with keep_failure, one whose camera failed stays,
        so that the next capture raises its error (a fault, as a capture at home)."""
        pre = self._prefetch
        if keep_failure and pre is not None and pre.failed:
            return
        if pre is not None:
            pre.cancel()
        self._prefetch = self._prefetched = None

    def _skip_home(self) -> bool:
        """After a place: the next frame is already taken (arm out of view), so the arm goes
        from the bin straight to the next object — unless the run is about to stop."""
        pre = self._prefetch
        with self._cv:
            ending = (self.stop_requested or self._exit_requested
                      or self._cycles_this_start >= self.max_cycles)
        return pre is not None and not ending and pre.wait_captured(timeout_s=2.0)

    def _go_home_if_away(self) -> None:
        home = self.dev.model.spec.home_rad
        if np.max(np.abs(self.dev.arm.get_joint_positions() - home)) > 1e-3:
            self._execute([self._joint_move(home, "home")])

    # At most this many grasp candidates go to IK and trajectory planning per cycle (each
    # costs a few ms); the planner ranks them, so the first usually plans.
    MAX_MOTION_TRIES = 6

    def _planner_inputs(self) -> tuple[PerceptionParams, GripperGeometry]:
        if getattr(self, "_planner_cfg", None) is None:
            params = PerceptionParams(**self.cfg.system.perception.model_dump(
                exclude={"method", "checkpoint"}))
            self._planner_cfg = (params, gripper_geometry_of(self.cfg, self.dev.gripper.can_preshape))
        return self._planner_cfg

    def _scene(self) -> SceneCloud:
        """The voxel cloud the detector saw, labelled with its instances (a detector that
        keeps none: the cloud cropped to the pick area and voxelised here)."""
        return observed_scene(self.detector, self.cloud.p_base, self.instances, self.pick_area.min_m,
                              self.pick_area.max_m, self.cfg.system.perception.voxel_size_m)

    def _plan_grasps(self, eligible: list[Instance]) -> GraspPlan:
        params, geometry = self._planner_inputs()
        t0 = time.perf_counter()
        plan = plan_grasps(self._scene(), eligible, self.detector.table_plane(), geometry,
                           params, self.failed_grasps)
        ms = (time.perf_counter() - t0) * 1e3
        self.rec.grasp_ms = round(self.rec.grasp_ms + ms, 2)
        self.rec.planning_ms += ms
        self.plans.append(plan)
        return plan

    def _select(self) -> str:
        """Alg. 1: stop when max(SC) < C_θ; else plan grasps for the instances above it on
        the whole observed scene (perception.grasp_planner: candidates over yaw, offset and
        depth, checked for collisions, support, width and antipodality; failed grasps
        excluded) and take the first of the planner's ranking (perception.grasp_selection:
        SC order or SC × quality) that IK and trajectory planning accept. Every instance
        not taken is listed in the cycle record's `rejected` with its reason."""
        s = self.cfg.system
        ranked = grasp_order(self.instances, s.perception.c_theta)
        eligible = []
        for inst in ranked:
            spot = self._spot_of(inst.center_base)
            if spot is not None and spot.given_up:
                self.rec.rejected.append({"instance": inst.instance_id,
                                          "reason": f"its spot was given up after "
                                                    f"{spot.failures} failed grasp(s)"})
                continue
            eligible.append(inst)
        refused: dict[int, list[str]] = {}
        while eligible:  # sc_order plans up to the first instance with a feasible grasp
            plan = self._plan_grasps(eligible)
            self.rec.rejected.extend(plan.rejected())
            eligible = plan.remaining
            for grasp in plan.choices[:self.MAX_MOTION_TRIES]:
                try:
                    self.approach_plan = self._plan_approach(grasp)
                except MotionError as exc:
                    refused.setdefault(grasp.instance_id, []).append(str(exc))
                    continue
                self.grasp = grasp
                self.rec.chosen = inst_id = grasp.instance_id
                score = next(i.score for i in ranked if i.instance_id == inst_id)
                self.rec.grasp = {"center_m": np.round(grasp.center_base, 4).tolist(),
                                  "tcp_m": np.round(grasp.T_base_tcp[:3, 3], 4).tolist(),
                                  "yaw_rad": round(float(grasp.yaw_rad), 4),
                                  "width_m": round(float(grasp.width_m), 4),
                                  "score": round(float(score), 4),
                                  "quality": round(float(grasp.quality), 4),
                                  "selection": plan.selection,
                                  "checks": grasp.checks}
                self._note_refused(refused)
                pts = self.cloud.p_base[next(i for i in ranked if i.instance_id == inst_id).point_idx]
                tcp = grasp.T_base_tcp[:3, 3]
                reach = float(np.max(np.linalg.norm(pts - tcp, axis=1), initial=0.0))
                table = self.detector.table_plane()
                if may_hold_unseen(table.height_above(pts)):  # it may reach down to the table
                    reach = max(reach, float(table.height_above(tcp[None])[0]))
                self.held_radius_m = HELD_MARGIN_M + reach
                self._spend(self._compute_s("planning", self.rec.planning_ms / 1e3))
                return "selected"
        self._note_refused(refused)
        self._go_home_if_away()  # the last retreat may have skipped home (overlapped capture)
        gone = self.given_up_spots()
        if not ranked:
            self.end_reason = nothing_to_grasp(self.instances, s.perception.c_theta)
        else:
            self.end_reason = (f"no graspable instance left: none of the {len(ranked)} "
                               f"instance(s) with SC >= C_theta={s.perception.c_theta} has a "
                               f"feasible, reachable grasp (see `rejected`)")
            if gone:
                self.end_reason += (f"; gave up {len(gone)} spot(s): " +
                                    ", ".join(f"({p.xy_m[0]:.3f}, {p.xy_m[1]:.3f})" for p in gone))
        self.rec.outcome = "done"
        self.rec.reason = self.end_reason
        return "nothing_left"

    def _note_refused(self, refused: dict[int, list[str]]) -> None:
        """Grasp candidates that IK or trajectory planning refused, per instance."""
        for inst_id, problems in refused.items():
            self.rec.rejected.append({"instance": inst_id, "reason": f"motion planning refused "
                                      f"{len(problems)} candidate(s): {problems[0]}"})

    def _plan_approach(self, grasp: GraspCandidate) -> list[JointTrajectory]:
        """Joint move to the pre-grasp pose above the object, then straight down the tool
        axis. A joint move whose arm or open gripper would come within TRANSIT_CLEARANCE_M
        of the observed scene (the grasped instance aside) goes over it instead
        (`_transit_over_scene`)."""
        T_grasp = grasp.T_base_tcp
        T_pre = pregrasp_pose(grasp, self.cfg.system.motion.approach_height_m)
        home = self.dev.model.spec.home_rad
        q_pre = self._ik(T_pre, home)
        for T in (T_pre, T_grasp):
            problem = self.dev.safety.check_pose(T)
            if problem:
                raise MotionError(problem)
        others = SceneObstacles(self._scene_without(grasp))
        transit = [self._joint_move(q_pre, "transit")]
        if others.first_hit(self.dev.model, transit[0].q_rad, TRANSIT_CLEARANCE_M) is not None:
            transit = self._over_scene(T_pre, q_pre, others, 0.0, "transit")
        descend = self._linear_move(q_pre, T_grasp, "descend")
        return [*transit, descend]

    def _scene_without(self, grasp: GraspCandidate) -> np.ndarray:
        """Points of the observed scene but those of the grasped instance (or pair)."""
        scene = self._scene()
        mine = [grasp.instance_id, grasp.checks.get("pair_with")]
        return scene.p_base[~np.isin(scene.label, [i for i in mine if i is not None])]

    def _over_scene(self, T_goal: np.ndarray, q_goal: np.ndarray, others: SceneObstacles,
                    hang_m: float, label: str) -> list[JointTrajectory]:
        """Up to TRANSIT_OVER_M above the highest observed point, plus `hang_m` for what
        hangs below the TCP (straight up first when lower), across by a joint move,
        straight down to T_goal; MotionError when that too comes near the scene."""
        z = float(others.points[:, 2].max(initial=T_goal[2, 3])) + TRANSIT_OVER_M + hang_m
        moves, q = [], self.dev.arm.get_joint_positions()
        T_now = self.dev.model.fk(q)
        if T_now[2, 3] < z:
            T_up = T_now.copy()
            T_up[2, 3] = z
            moves.append(self._linear_move(q, T_up, f"{label}_up"))
            q = moves[-1].q_rad[-1]
        T_over = T_goal.copy()
        T_over[2, 3] = max(z, T_goal[2, 3])
        q_over = self._ik(T_over, q_goal)
        moves.append(self._timed_plan(plan_joint_move, q, q_over, self.limits, label=label))
        if T_over[2, 3] > T_goal[2, 3]:
            moves.append(self._linear_move(q_over, T_goal, f"{label}_down"))
        for move in moves:
            hit = others.first_hit(self.dev.model, move.q_rad, TRANSIT_CLEARANCE_M)
            if hit is not None:
                k, link, p = hit
                raise MotionError(f"{move.label} would bring the {link} within "
                                  f"{TRANSIT_CLEARANCE_M * 1e3:.0f} mm of the scene at "
                                  f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m")
        return moves

    def _open_for_grasp(self) -> None:
        """Open fully, or to a rim grasp's pre-shape width: its pads pass either side of
        the wall (opened fully after a miss, the pad in the hollow would run into the far
        side of a ring)."""
        width = self.grasp.preshape_width_m
        if width is None:
            self.dev.gripper.open(timeout_s=5.0)
        else:
            self.dev.gripper.preshape(width, timeout_s=5.0)

    def _approach(self) -> str:
        self._open_for_grasp()
        self._execute(self.approach_plan)
        return "approached"

    def _grasp(self) -> str:
        self.attempts += 1
        result = self.dev.gripper.close_jaws(timeout_s=5.0)
        if result.caught:
            self.holding = True
            return "caught"
        reason = getattr(self.dev.gripper, "last_reason", "") or "gripper closed on nothing"
        self.rec.outcome, self.rec.reason = "missed", reason
        self._record_failure(self.grasp.center_base, reason)
        self._open_for_grasp()
        return "missed"

    def _lift_pose(self) -> np.ndarray:
        T = self.dev.arm.get_tcp_pose().copy()
        T[2, 3] = max(T[2, 3], self.grasp.top_z_m) + self.cfg.system.motion.lift_height_m
        return T

    def _lift(self) -> str:
        q = self.dev.arm.get_joint_positions()
        self._execute([self._linear_move(q, self._lift_pose(), "lift")])
        if self.dev.gripper.width_m() < self.cfg.gripper.min_width_m:
            reason = getattr(self.dev.gripper, "last_reason", "") or "object slipped out while lifting"
            self.rec.outcome, self.rec.reason = "slipped", reason
            self._record_failure(self.grasp.center_base, reason)
            self.holding = False
            return "slipped"
        return "lifted"

    def _place_target(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                      np.ndarray | None]:
        """(T_place, q_place, T_release, q_over): over place.xyz with the wrist turned as
        the held object needs, where to come down to before letting go (None: let go
        there), and the joints over place.xyz at the lift height to carry to first when
        more than was seen may hang in the jaws (None: straight to q_place; cell.place);
        place.xyz at place.yaw_rad where the arm cannot reach those."""
        place, q = self.cfg.system.place, self.dev.arm.get_joint_positions()
        ids = {self.grasp.instance_id, self.grasp.checks.get("pair_with")}  # a pair: both
        seen = [i.point_idx for i in self.instances if i.instance_id in ids]
        held = self.cloud.p_base[np.concatenate(seen)] if seen else np.zeros((0, 3))
        T_place, z = place_pose(held, self.grasp.T_base_tcp, place.xyz, place.yaw_rad,
                                place.bin_min, place.bin_max, place.rim_z_m,
                                spot_index=self.objects_picked)
        T_release = None
        if z < T_place[2, 3]:
            T_release = T_place.copy()
            T_release[2, 3] = z
        over_z = carry_over_z(self.detector.table_plane().height_above(held),
                              float(self.dev.arm.get_tcp_pose()[2, 3]), float(T_place[2, 3]))
        T_over = None
        if over_z is not None:
            if self.rec is not None and self.rec.grasp is not None:
                self.rec.grasp["carry_over_z_m"] = round(over_z, 4)
            T_over = T_place.copy()
            T_over[2, 3] = over_z
        safe = all(self.dev.safety.check_pose(T) is None
                   for T in (T_place, T_release, T_over) if T is not None)
        if safe:
            try:
                q_over = None if T_over is None else self._ik(T_over, q)
                return T_place, self._ik(T_place, q if q_over is None else q_over), T_release, q_over
            except MotionError as exc:
                log.info("letting go at place.xyz: the turned wrist is out of reach (%s)", exc)
        plain = tool_down_pose(np.asarray(place.xyz, dtype=float), place.yaw_rad)
        return plain, self._ik(plain, q), None, None

    def _carry(self, q_place: np.ndarray, q_over: np.ndarray | None) -> list[JointTrajectory]:
        """The moves over the bin, the joint move among them labelled `to_place`: that one
        move, or, when its arm or gripper would come within TRANSIT_CLEARANCE_M of the
        observed scene (the held instance aside), straight up until what the jaws hold
        clears the highest observed point by TRANSIT_OVER_M, across, and down to where the
        carry would have ended (`_over_scene`). MuJoCo, System I
        scenario 5 seed 242: carrying a box, a finger swept a mug off the can it stood on
        and out of the pick area."""
        q_goal = q_place if q_over is None else q_over
        carry = self._joint_move(q_goal, "to_place")
        if self.cloud is None:  # carried to the bin after a reset: nothing seen since
            return [carry]
        others = SceneObstacles(self._scene_without(self.grasp))
        if others.first_hit(self.dev.model, carry.q_rad, TRANSIT_CLEARANCE_M) is None:
            return [carry]
        T_goal = self.dev.model.fk(q_goal)
        hang = self.held_radius_m  # as far as the held object reaches from the TCP
        try:
            return self._over_scene(T_goal, q_goal, others, hang, "to_place")
        except MotionError as exc:
            log.info("carrying straight to the bin: %s", exc)
            return [carry]

    def _place(self) -> str:
        T_place, q_place, T_release, q_over = self._place_target()
        moves = self._carry(q_place, q_over)
        k = next(i for i, m in enumerate(moves) if m.label == "to_place")
        self._execute(moves[:k])
        self._start_prefetch(moves[k], self.held_radius_m)
        self._execute(moves[k:])
        if q_over is not None and self.dev.gripper.width_m() >= self.cfg.gripper.min_width_m:
            self._execute([self._linear_move(self.dev.arm.get_joint_positions(), T_place,
                                             "down_to_place")])
        lost = self.dev.gripper.width_m() < self.cfg.gripper.min_width_m
        if T_release is not None and not lost:
            self._execute([self._linear_move(self.dev.arm.get_joint_positions(), T_release,
                                             "into_bin")])
        self.dev.gripper.open(timeout_s=5.0)
        self.holding = False
        if T_release is not None and not lost:  # back up before anything moves sideways
            self._execute([self._linear_move(self.dev.arm.get_joint_positions(), T_place, "out_of_bin")])
        if lost:  # the jaws closed on the way: the object fell out during the carry
            reason = getattr(self.dev.gripper, "last_reason", "") or "the object fell out of the jaws"
            self.rec.outcome, self.rec.reason = "dropped", f"on the way to the bin: {reason}"
            return "placed"
        self.objects_picked += 1
        self.rec.outcome = "placed"
        return "placed"

    def _retreat(self) -> str:
        T_now = self.dev.arm.get_tcp_pose()
        floor_z = self.grasp.top_z_m + self.cfg.system.motion.approach_height_m
        if T_now[2, 3] < floor_z:  # after a miss the fingers are still down at the object
            T_up = T_now.copy()
            T_up[2, 3] = floor_z
            self._execute([self._linear_move(self.dev.arm.get_joint_positions(), T_up, "retreat_up")])
        if self.rec.outcome == "placed" and self._skip_home():
            return "retreated"  # the next frame is taken: from the bin to the next object
        self._drop_prefetch(keep_failure=True)
        home = self._joint_move(self.dev.model.spec.home_rad, "home")
        if self._prefetch is None:  # after a miss or a drop: capture on the way home
            self._start_prefetch(home, held_radius_m=0.0)
        self._execute([home])
        return "retreated"
