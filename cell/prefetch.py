"""The next frame, captured and detected while the arm carries an object to the bin (paper
Alg. 1 with its capture overlapped; `cell.overlap_capture`).

A Prefetch starts with the carry move. Its worker waits until the arm's measured joints
have passed the first sample of that move from which the arm, and the object it holds,
stay out of the camera's view of the pick area (motion.visibility.ViewVolume), captures a
frame, checks that the arm was still clear once the exposure ended, and runs perception on
it. The next cycle takes that frame and detection instead of capturing at home, and the arm
goes from the bin straight to the next object. A frame with the arm in view is never used:
when the arm never clears the view, or anything fails, the cell captures at home as before.

Simulated time (twins): capture and compute time pass on the simulated clock too (a real
cell waits for them), so the prefetch notes when capture (the camera model's
`capture_time_s`) + perception (`sim.perception_time_s`, or as measured) would have
finished, and the next cycle waits until then if the arm got back sooner. Twins run faster
than the wall clock, so simulated time stops at the first clear sample of the carry until
the frame is taken (SimContext.hold_at): the capture is at that instant, run after run.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hal.base import Arm, Camera, Frame
from motion.robot import RobotModel
from motion.types import JointTrajectory
from motion.visibility import ViewVolume
from perception.types import Instance, PointCloud


POLL_S = 0.004  # how often the worker reads the arm's joints while it waits
AT_SAMPLE_TOL_RAD = 1e-3  # beyond half a sample step: the arm is at a sample when this close
# One long-lived worker thread: a fresh thread per carry pays for new native thread pools
# (measured here: a 1.5 s frame_to_cloud on some fresh threads, against 0.2 s).
_WORKER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-prefetch")


@dataclass
class Prefetched:
    """A frame taken with the arm out of view, and what perception found in it (or the
    error that stopped either)."""

    frame: Frame | None  # None: the capture failed (error)
    cloud: PointCloud | None  # None: perception failed (error)
    instances: list[Instance]
    perception_ms: float
    ready_sim_s: float | None  # simulated time at which capture + perception were done
    error: Exception | None = None  # what failed, for the cell to raise in its own step


Perceive = Callable[[Frame], tuple[PointCloud, list[Instance], float]]


class Prefetch:
    """One overlapped capture (module docstring). `perceive(frame)` returns the cloud,
    the instances and the perception time in ms; `sim` is the twins' SimContext or None."""

    def __init__(self, arm: Arm, camera: Camera, model: RobotModel, view: ViewVolume,
                 carry: JointTrajectory, held_radius_m: float, perceive: Perceive,
                 sim=None, capture_time_s: float = 0.0, timeout_s: float = 30.0,
                 worker: Executor | None = None, perception_time_s: float | None = None) -> None:
        self._arm, self._camera, self._model, self._view = arm, camera, model, view
        self._carry, self._held = carry, held_radius_m
        self._perceive, self._sim, self._timeout_s = perceive, sim, timeout_s
        self._capture_time_s = capture_time_s
        self._perception_time_s = perception_time_s  # simulated; None: as measured
        self._clear_from = view.first_clear_index(model, carry.q_rad, held_radius_m=held_radius_m)
        steps = np.abs(np.diff(carry.q_rad, axis=0))
        self._at_tol = 0.5 * float(steps.max(initial=0.0)) + AT_SAMPLE_TOL_RAD
        self._sim_at_capture: float | None = None
        self._hold = None  # simulators.context.SimHold at the clear sample (twins)
        self._frame_taken = False
        self._captured = threading.Event()
        self._done = threading.Event()
        self._cancel = threading.Event()
        self.result: Prefetched | None = None
        self.why_not = ""
        self._worker = worker or _WORKER

    @property
    def possible(self) -> bool:
        """The carry leaves the view at some sample (else there is nothing to overlap)."""
        return self._clear_from is not None

    def start(self) -> "Prefetch":
        """Start with the carry (call just before executing it)."""
        if not self.possible:
            self.why_not = "the arm does not leave the camera's view of the pick area"
            self._captured.set()
            self._done.set()
            return self
        if self._sim is not None:
            # Twins may run faster than the wall clock: simulated time stops at the clear
            # sample until the frame is taken, so the capture is at that instant exactly.
            self._hold = self._sim.hold_at(self._sim.sim_time_s
                                           + float(self._carry.t_s[self._clear_from]))
        self._worker.submit(self._run)
        return self

    def wait_captured(self, timeout_s: float) -> bool:
        """True once a frame was taken with the arm out of view."""
        self._captured.wait(timeout_s)
        return self._frame_taken

    def take(self, timeout_s: float) -> Prefetched | None:
        """The prefetched frame and detection (waiting for perception to finish), or None."""
        if not self._done.wait(timeout_s):
            self.cancel()
            self.why_not = self.why_not or f"perception did not finish within {timeout_s:.1f} s"
            return None
        return self.result

    @property
    def failed(self) -> bool:
        """The capture raised (its error is in `result`)."""
        r = self.result
        return r is not None and r.frame is None and r.error is not None

    def cancel(self) -> None:
        self._cancel.set()
        if self._hold is not None:
            self._hold.release()

    def _run(self) -> None:
        """Capture when clear, then perceive. Device and perception errors (a corrupt frame,
        a bug) are kept in the result and raised by the cell where it would have met them
        without the overlap (capturing, detecting); only an arm in view falls back."""
        try:
            try:
                frame = self._capture_when_clear()
            except Exception as exc:  # the camera failed: as a capture at home would
                self._keep(Prefetched(None, None, [], 0.0, None, error=exc))
                return
            if frame is None:
                return
            self._frame_taken = True
            self._captured.set()
            try:
                cloud, instances, ms = self._perceive(frame)
            except Exception as exc:  # e.g. a corrupt frame: raised when the cell detects
                self._keep(Prefetched(frame, None, [], 0.0, None, error=exc))
                return
            spent = ms / 1e3 if self._perception_time_s is None else self._perception_time_s
            ready = None if self._sim is None else self._sim_at_capture + self._capture_time_s + spent
            self._keep(Prefetched(frame, cloud, instances, ms, ready))
        finally:
            self._captured.set()
            self._done.set()

    def _keep(self, result: Prefetched) -> None:
        if not self._cancel.is_set():  # a cancelled prefetch's frame is stale
            self.result = result

    def _capture_when_clear(self) -> Frame | None:
        deadline = time.monotonic() + self._timeout_s
        ready = self._hold.reached.is_set if self._hold is not None else self._past_clear_sample
        while not ready():
            if self._cancel.is_set() or time.monotonic() > deadline:
                self.why_not = "the arm did not clear the camera's view in time"
                return None
            time.sleep(POLL_S)
        try:
            self._sim_at_capture = None if self._sim is None else self._sim.sim_time_s
            frame = self._camera.capture(timeout_s=5.0)
            if self._view.occluded_by(self._model, self._arm.get_joint_positions(),
                                      held_radius_m=self._held):
                self.why_not = "the arm was back in the camera's view after the exposure"
                return None
        finally:
            if self._hold is not None:
                self._hold.release()
        return frame

    def _past_clear_sample(self) -> bool:
        """The measured joints are at a carry sample at or after the first clear one, and
        out of view themselves."""
        q = self._arm.get_joint_positions()
        dist = np.max(np.abs(self._carry.q_rad - q), axis=1)
        at = int(np.argmin(dist))
        return (at >= self._clear_from and dist[at] <= self._at_tol
                and not self._view.occluded_by(self._model, q, held_radius_m=self._held))
