"""Digital twin of a 6-axis arm: plays joint trajectories on the simulated clock.

Each trajectory sample moves the shared TCP pose (and the joints the camera twin renders
the arm at), advances `SimContext.sim_time_s` by its interval (physics, when on, steps
over it towards that pose), and waits interval / speed_factor of wall time (no wait when
it is inf).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from hal.arms.moves import checked_line
from hal.base import Arm, ArmState, ArmStatus, MoveResult, ReleaseGuard
from hal.errors import DeviceFault, DeviceTimeout
from hal.options import TwinOptions
from hal.registry import register
from motion.robot import RobotModel
from motion.safety import SafetyLimits
from motion.types import JointTrajectory
from simulators.context import SimContext


@register("arm", "sim")
class SimArm(Arm):
    """Simulated arm starting at the model's home; `inject_fault` drives the fault paths."""

    Options = TwinOptions

    def __init__(
        self, model: RobotModel, safety: SafetyLimits, options: dict, sim: SimContext
    ) -> None:
        super().__init__(safety)
        self.model = model
        self.options = dict(options)  # real-arm options (host, port) mean nothing here
        self.sim = sim
        self._lock = threading.Lock()
        self._halt = threading.Event()  # set by stop / e-stop / fault: the move ends now
        self._q = model.home_rad
        self._qd = np.zeros_like(self._q)
        self._state = ArmState.IDLE
        self._error_code: int | None = None
        self._message = ""
        self._fault_persists = False

    # ------------------------------------------------------------ lifecycle
    def _connect(self, timeout_s: float) -> None:
        q = self.get_joint_positions()
        self.sim.arm_model, self.sim.arm_q_rad = self.model, q  # what the camera twin renders
        self.sim.set_tcp(self.model.fk(q))

    def _close(self) -> None:
        self.stop()

    # ------------------------------------------------------------ motion
    def _execute(self, trajectory: JointTrajectory, timeout_s: float) -> MoveResult:
        with self._lock:
            self._raise_if_unhealthy()
            self._halt.clear()
            self._state = ArmState.MOVING
        wall_start = time.monotonic()
        speed = self.sim.speed_factor
        t = trajectory.t_s
        for i in range(1, len(t)):
            if not math.isinf(speed):
                wait_s = wall_start + t[i] / speed - time.monotonic()
                # Waiting on the halt event lets stop() cut the wait short.
                if wait_s > 0:
                    self._halt.wait(wait_s)
            if self._halt.is_set():
                return self._halted(trajectory, float(t[i - 1]))
            if time.monotonic() - wall_start > timeout_s:
                self._finish(ArmState.STOPPED)
                raise DeviceTimeout(
                    f"trajectory {trajectory.label!r} ({trajectory.duration_s:.2f} s) did not "
                    f"finish within {timeout_s:.2f} s of wall time"
                )
            q = trajectory.q_rad[i].copy()
            with self._lock:
                self._q = q
                self._qd = trajectory.qd_rad_s[i].copy()
            # The sample's TCP first, then its interval: physics (sim.physics: mujoco) steps
            # the hand towards the pose the arm reaches at the end of the interval. The
            # camera twin renders the arm at q (never changed in place: _q is replaced).
            self.sim.arm_q_rad = q
            self.sim.set_tcp(self.model.fk(q))
            self.sim.advance(float(t[i] - t[i - 1]))
        self._finish(ArmState.IDLE)
        return MoveResult(completed=True, duration_s=trajectory.duration_s)

    def _move_linear(self, T_base_tcp_goal: np.ndarray, speed_m_s: float, timeout_s: float) -> MoveResult:
        """Like a controller's native linear move: plan and check the line here (as the
        vendor drivers do), then run it through `execute`."""
        trajectory = checked_line(self.model, self.safety, self.get_joint_positions(),
                                  T_base_tcp_goal, speed_m_s)
        return self.execute(trajectory, timeout_s)

    def _halted(self, trajectory: JointTrajectory, reached_s: float) -> MoveResult:
        """End a move cut short by stop(), an e-stop or a fault; the arm holds its pose."""
        with self._lock:
            self._qd = np.zeros_like(self._q)
            if self._state == ArmState.MOVING:
                self._state = ArmState.STOPPED
                return MoveResult(completed=False, duration_s=reached_s)
            state, code, message = self._state, self._error_code, self._message
        what = "emergency stop" if state == ArmState.ESTOP else message
        raise DeviceFault(f"{what} during trajectory {trajectory.label!r}", code)

    def _finish(self, state: ArmState) -> None:
        with self._lock:
            self._qd = np.zeros_like(self._q)
            if self._state == ArmState.MOVING:
                self._state = state

    def _raise_if_unhealthy(self) -> None:
        if self._state == ArmState.ESTOP:
            raise DeviceFault("emergency stop is latched; call clear_fault()")
        if self._state == ArmState.FAULT:
            raise DeviceFault(f"arm is faulted: {self._message}; call clear_fault()",
                              self._error_code)

    def stop(self) -> None:
        self._halt.set()

    def _emergency_stop(self) -> None:
        with self._lock:
            self._state = ArmState.ESTOP
            self._message = "emergency stop"
        self._halt.set()

    def inject_fault(self, code: int, message: str, persistent: bool = False) -> None:
        """Test hook: the arm faults now (a running move ends with DeviceFault); with
        `persistent`, clear_fault() fails too, as for a fault that needs a technician."""
        with self._lock:
            if self._state != ArmState.ESTOP:
                self._state = ArmState.FAULT
                self._error_code, self._message = code, message
            self._fault_persists = persistent
        self._halt.set()

    def repair(self) -> None:
        """Test hook: a technician has fixed the persistent fault of inject_fault; the next
        clear_fault() clears it."""
        with self._lock:
            self._fault_persists = False

    def _clear_fault(self, timeout_s: float, guard: ReleaseGuard) -> None:
        with guard, self._lock:
            if self._state not in (ArmState.FAULT, ArmState.ESTOP):
                return
            if self._fault_persists:
                raise DeviceFault(f"fault persists after clear: {self._message}",
                                  self._error_code)
            self._state = ArmState.IDLE
            self._error_code, self._message = None, ""

    # ------------------------------------------------------------ state
    def get_status(self) -> ArmStatus:
        with self._lock:
            return ArmStatus(state=self._state, error_code=self._error_code,
                             message=self._message, joint_velocity_rad_s=self._qd.copy())

    def get_joint_positions(self) -> np.ndarray:
        with self._lock:
            return self._q.copy()

    def get_tcp_pose(self) -> np.ndarray:
        return self.model.fk(self.get_joint_positions())
