"""Typed device interfaces: one ABC per device kind, one lifecycle contract for all.

Frames and units: `T_a_b` is the pose of frame b in frame a (`p_a = T_a_b @ p_b`);
metres, radians and seconds everywhere here. Vendor units live only inside drivers.
"""

from __future__ import annotations

import abc
import enum
import math
import threading
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from hal.errors import DeviceFault, NotConnected, PreshapeUnsupported, SafetyViolation
from motion.safety import SafetyLimits
from motion.types import JointTrajectory


class Device(abc.ABC):
    """Lifecycle shared by every device: connect/close, `is_connected`, context manager."""

    def __init__(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, timeout_s: float = 5.0) -> None:
        self._connect(timeout_s)
        self._connected = True

    def close(self) -> None:
        if self._connected:
            self._close()
        self._connected = False

    def _require_connected(self) -> None:
        if not self._connected:
            raise NotConnected(f"{type(self).__name__} is not connected; call connect() first")

    @abc.abstractmethod
    def _connect(self, timeout_s: float) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of `width_px` × `height_px`."""

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class Frame:
    """One capture. `depth_m` is H×W float32 metres, 0 where the camera has no return."""

    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray  # 4×4, hand-eye calibration (paper eq. 3)
    stamp_s: float
    serial: str
    color: np.ndarray | None = None  # H×W×3 uint8, registered to depth

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K


class Camera(Device):
    @abc.abstractmethod
    def capture(self, timeout_s: float = 2.0) -> Frame: ...

    @property
    @abc.abstractmethod
    def serial(self) -> str: ...


# ---------------------------------------------------------------- arms
class ArmState(enum.Enum):
    IDLE = "idle"
    MOVING = "moving"
    STOPPED = "stopped"  # halted by stop(); healthy, accepts new motion
    FAULT = "fault"  # needs clear_fault()
    ESTOP = "estop"  # needs clear_fault() once the e-stop is released


@dataclass(frozen=True)
class ArmStatus:
    state: ArmState
    error_code: int | None = None
    message: str = ""
    joint_velocity_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(6))


@dataclass(frozen=True)
class MoveResult:
    completed: bool  # False when stop() interrupted it
    duration_s: float  # device (or simulated) time the move took


# How long an emergency stop waits for a release command already in flight (see
# ReleaseGuard) before it goes out regardless: priority over strict ordering.
ESTOP_ORDER_WAIT_S = 0.05


class ReleaseGuard:
    """Orders the commands that release an arm (un-latch an e-stop, clear an alarm, enable,
    servo on) against emergency stops, for one clear_fault() call.

    `with guard:` around each release command: it runs only if no emergency_stop() has
    begun since the clear_fault() started (else DeviceFault, nothing sent), and it holds
    the arm's release lock, which emergency_stop() takes (for at most
    ESTOP_ORDER_WAIT_S) before it sends: a release command in flight reaches the
    controller before the e-stop, none after it. Drivers also commit their own "healthy"
    state under the guard, so an e-stop that comes during clear_fault() stays latched."""

    def __init__(self, arm: "Arm", generation: int) -> None:
        self._arm, self._generation = arm, generation

    def __enter__(self) -> "ReleaseGuard":
        self._arm._release_lock.acquire()
        if self._arm.estop_generation != self._generation:
            self._arm._release_lock.release()
            raise DeviceFault("an emergency stop arrived while the fault was being cleared; "
                              "the e-stop stays latched (reset again)")
        return self

    def __exit__(self, *exc) -> None:
        self._arm._release_lock.release()
        if self._arm._estop_unordered and self._arm.estop_generation != self._generation:
            # an e-stop gave up waiting for this command and went out first: say it again
            # so that it is the last thing the controller heard
            self._arm._estop_unordered = False
            self._arm._emergency_stop()


class Arm(Device):
    """An arm that executes joint trajectories. Every trajectory is checked against
    `safety` (joint limits + workspace box) here, before any driver sends it.

    Emergency stops win over everything (issue: a reset racing an e-stop released the
    controller): emergency_stop() counts a generation and calls the driver's
    `_emergency_stop()` at once, on the driver's own path (no lock shared with moves);
    clear_fault() hands the driver a ReleaseGuard for that generation."""

    def __init__(self, safety: SafetyLimits) -> None:
        super().__init__()
        self.safety = safety
        self._release_lock = threading.Lock()
        self._generation_lock = threading.Lock()
        self._estop_generation = 0
        self._estop_unordered = False  # the last e-stop did not wait for a release in flight

    @property
    def estop_generation(self) -> int:
        """How many emergency stops have begun on this arm."""
        return self._estop_generation

    def execute(self, trajectory: JointTrajectory, timeout_s: float) -> MoveResult:
        """Run `trajectory` to the end (blocking); raises SafetyViolation before moving
        if any sample leaves the joint limits or the workspace box, or the trajectory does
        not start at the measured joint positions."""
        self._require_connected()
        problem = (self.safety.check_trajectory(trajectory)
                   or self.safety.check_start(trajectory, self.get_joint_positions()))
        if problem is not None:
            raise SafetyViolation(problem)
        return self._execute(trajectory, timeout_s)

    @abc.abstractmethod
    def _execute(self, trajectory: JointTrajectory, timeout_s: float) -> MoveResult: ...

    def move_linear(self, T_base_tcp_goal: np.ndarray, speed_m_s: float, timeout_s: float) -> MoveResult:
        """Straight TCP line from the current pose to `T_base_tcp_goal` (blocking). The goal
        is checked against the workspace box first; the box is convex, so the whole line
        stays inside it. Joint limits along the line are the driver's to check."""
        self._require_connected()
        problem = self.safety.check_pose(T_base_tcp_goal)
        if problem is not None:
            raise SafetyViolation(problem)
        return self._move_linear(np.asarray(T_base_tcp_goal, dtype=float), speed_m_s, timeout_s)

    @abc.abstractmethod
    def _move_linear(self, T_base_tcp_goal: np.ndarray, speed_m_s: float, timeout_s: float) -> MoveResult: ...

    @abc.abstractmethod
    def get_joint_positions(self) -> np.ndarray:
        """Measured joint positions, rad."""

    @abc.abstractmethod
    def get_tcp_pose(self) -> np.ndarray:
        """T_base_tcp, 4×4."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt motion now; safe to call from another thread while execute() runs."""

    @abc.abstractmethod
    def get_status(self) -> ArmStatus: ...

    def clear_fault(self, timeout_s: float = 5.0) -> None:
        """Clear a fault / released e-stop; raises DeviceFault if the device stays unhealthy
        or an emergency stop begins meanwhile (then it stays latched)."""
        self._clear_fault(timeout_s, ReleaseGuard(self, self._estop_generation))

    @abc.abstractmethod
    def _clear_fault(self, timeout_s: float, guard: ReleaseGuard) -> None:
        """Send every command that releases the arm, and commit the healthy state, inside
        `with guard:`."""

    def emergency_stop(self) -> None:
        """Stop at once and latch ESTOP until a clear_fault() that begins after this call.
        Safe from any thread at any time; never waits for a move."""
        with self._generation_lock:
            self._estop_generation += 1
        ordered = self._release_lock.acquire(timeout=ESTOP_ORDER_WAIT_S)
        self._estop_unordered = not ordered
        try:
            self._emergency_stop()
        finally:
            if ordered:
                self._release_lock.release()

    def _emergency_stop(self) -> None:
        """The vendor's e-stop; drivers override (the default only halts motion)."""
        self.stop()


@runtime_checkable
class ToolIO(Protocol):
    """Digital I/O at the arm's tool flange (a pneumatic or electric gripper wired to it)."""

    def set_tool_output(self, index: int, on: bool, timeout_s: float = 1.0) -> None: ...

    def get_tool_input(self, index: int, timeout_s: float = 1.0) -> bool: ...


# ---------------------------------------------------------------- grippers
@dataclass(frozen=True)
class GripResult:
    caught: bool
    width_m: float


class Gripper(Device):
    @property
    @abc.abstractmethod
    def max_opening_m(self) -> float: ...

    @abc.abstractmethod
    def open(self, timeout_s: float = 3.0) -> None: ...

    # The jaws can be sent to a given opening (`preshape`); a binary gripper (a valve, open
    # or shut) cannot. A class attribute, so a tool with no device (`cell detect`) can ask
    # the configured driver's class.
    PRESHAPE: ClassVar[bool] = False

    @property
    def can_preshape(self) -> bool:
        return self.PRESHAPE

    def preshape(self, width_m: float, timeout_s: float = 3.0) -> None:
        """Move the jaws to an opening of `width_m` and stop there (blocking), e.g. before
        a rim grasp, whose pads pass either side of a wall narrower than the full
        opening. Raises ValueError unless 0 < width_m <= max_opening_m, and
        PreshapeUnsupported (nothing moves) where `can_preshape` is False."""
        self._require_connected()
        if not self.can_preshape:
            raise PreshapeUnsupported(f"{type(self).__name__} cannot pre-shape its jaws "
                                      f"(it only opens and closes fully)")
        width_m = float(width_m)
        if not (math.isfinite(width_m) and 0.0 < width_m <= self.max_opening_m):
            raise ValueError(f"pre-shape width must be in (0, {self.max_opening_m:.4f}] m, "
                             f"got {width_m!r}")
        self._preshape(width_m, timeout_s)

    def _preshape(self, width_m: float, timeout_s: float) -> None:
        """The driver's move to `width_m` (validated); every driver whose can_preshape is
        True implements it."""
        raise NotImplementedError

    @abc.abstractmethod
    def close_jaws(self, timeout_s: float = 3.0) -> GripResult:
        """Close until contact or fully shut; `caught` says whether something is held."""

    @abc.abstractmethod
    def width_m(self) -> float: ...

    @property
    def faulted(self) -> bool:
        """A fault is latched: nothing moves the jaws until clear_fault()."""
        return False

    def clear_fault(self, timeout_s: float = 5.0) -> None:
        """Clear a latched fault (re-activating may move the jaws); raises DeviceFault if
        the gripper stays faulted. Grippers that latch nothing have nothing to clear."""
