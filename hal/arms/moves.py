"""A planned JointTrajectory as controller moves: the part the arm drivers (hal.arms.dobot,
hal.arms.elite) share; the command formats and speed units stay in each driver.

Why controller moves, not streamed servo points: the cell's trajectories are single
rest-to-rest segments (motion.trajectory: plan_joint_move is a straight line in joint space,
plan_linear_move a straight TCP line), so one controller move reproduces each with the
vendor's own jerk-limited interpolator, needs no hard-real-time 8 ms streaming from Python,
and lets an emulator play the move at its twin's speed factor.

`controller_moves` classifies a trajectory:
  - no sample moves → no move;
  - every sample within JOINT_LINE_TOL_RAD (per joint) of the joint-space chord
    q[0] → q[-1] → one joint move to the last sample;
  - else the TCP path is a straight line (every fk(sample) within TCP_LINE_TOL_M of the chord
    fk(first) → fk(last), its orientation within TCP_LINE_TOL_RAD of the orientation slerped
    at the sample's projection on the chord) → one linear move to the last sample;
  - else a chain of joint moves through samples decimated so every skipped sample lies
    within JOINT_LINE_TOL_RAD of its chord.
Each move carries the planned duration of its part of the trajectory.

`checked_line` is the check before a vendor linear move to a TCP goal: the model's plan of
the same line must keep the joints within limits and the TCP in the workspace.

Speed: `speed_percent` = 100 · T_full / T_planned, clamped to [1, cap], where T_full is the
duration the motion planner gives the same move at the model's full limits. A controller
speed s scales velocity by s, acceleration by s² and jerk by s³, i.e. slows the move uniformly
in time, so it takes T_full / s ≈ T_planned (exact for the emulators, close for
velocity-bound moves on a real controller).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import pinocchio as pin

from hal.errors import SafetyViolation
from motion.errors import MotionError
from motion.robot import RobotModel
from motion.safety import SafetyLimits
from motion.trajectory import plan_linear_move
from motion.types import JointTrajectory

JOINT_LINE_TOL_RAD = 1e-3
TCP_LINE_TOL_M = 1e-3
TCP_LINE_TOL_RAD = 1e-2
_NO_MOTION_RAD = 1e-9
_POINT_TURN_M = 1e-6  # a shorter TCP chord is a turn about the TCP: parametrised by angle


@dataclass(frozen=True)
class ControllerMove:
    kind: Literal["joint", "linear"]  # a linear move keeps the TCP on a straight line
    q_goal_rad: np.ndarray  # (6,)
    duration_s: float  # planned duration of this part of the trajectory


def controller_moves(trajectory: JointTrajectory, model: RobotModel,
                     min_line_m: float = 0.0) -> list[ControllerMove]:
    """The moves that reproduce `trajectory` (see the module docstring). A linear move is
    chosen only when the TCP travels at least `min_line_m` (a controller that times linear
    moves by TCP speed cannot time a turn on the spot)."""
    q = np.asarray(trajectory.q_rad, dtype=float)
    t = np.asarray(trajectory.t_s, dtype=float)
    if len(q) < 2 or np.max(np.abs(q - q[0])) < _NO_MOTION_RAD:
        return []
    if chord_deviation(q) <= JOINT_LINE_TOL_RAD:
        return [ControllerMove("joint", q[-1].copy(), float(t[-1] - t[0]))]
    if is_tcp_line([model.fk(qi) for qi in q], min_line_m):
        return [ControllerMove("linear", q[-1].copy(), float(t[-1] - t[0]))]
    ends = [0] + decimate(q, JOINT_LINE_TOL_RAD)
    return [ControllerMove("joint", q[b].copy(), float(t[b] - t[a]))
            for a, b in zip(ends, ends[1:])]


def checked_line(model: RobotModel, safety: SafetyLimits, q_start_rad: np.ndarray,
                 T_base_tcp_goal: np.ndarray, speed_m_s: float) -> JointTrajectory:
    """The planned TCP line q_start → goal, checked by `safety`; SafetyViolation when it
    cannot be planned or leaves the limits / workspace."""
    problem = safety.check_pose(T_base_tcp_goal)  # the goal first: the clearest reason
    if problem is not None:
        raise SafetyViolation(f"linear move refused: {problem}")
    try:
        plan = plan_linear_move(model, q_start_rad, T_base_tcp_goal, safety.limits, speed_m_s,
                                label="move_linear")
    except MotionError as exc:
        raise SafetyViolation(f"linear move refused: {exc}") from exc
    problem = safety.check_trajectory(plan)
    if problem is not None:
        raise SafetyViolation(f"linear move refused: {problem}")
    return plan


def speed_percent(full_speed_s: float, planned_s: float, cap: float = 100.0) -> float:
    """Controller speed (%) that stretches a move taking `full_speed_s` at 100 % to
    `planned_s`, clamped to [1, cap]."""
    return float(np.clip(100.0 * full_speed_s / max(planned_s, 1e-9), 1.0, cap))


def chord_deviation(q: np.ndarray) -> float:
    """Largest distance (per joint, rad) of the rows of q from the chord q[0] → q[-1]."""
    rel, d = q - q[0], q[-1] - q[0]
    dd = float(d @ d)
    s = np.zeros(len(q)) if dd < 1e-18 else np.clip(rel @ d / dd, 0.0, 1.0)
    return float(np.max(np.abs(rel - s[:, None] * d)))


def decimate(q: np.ndarray, tol_rad: float) -> list[int]:
    """Indices of waypoints (the last included, the first excluded), each chord as long as
    every sample it skips stays within `tol_rad` of it."""
    out, anchor, j = [], 0, 1
    while j < len(q):
        if j + 1 < len(q) and chord_deviation(q[anchor:j + 2]) <= tol_rad:
            j += 1
            continue
        out.append(j)
        anchor, j = j, j + 1
    return out


def is_tcp_line(T_base_tcp: Sequence[np.ndarray], min_length_m: float = 0.0) -> bool:
    """Whether the TCP poses lie on the straight line first → last (TCP_LINE_TOL_M), with
    the orientation slerped along it (TCP_LINE_TOL_RAD)."""
    p = np.array([T[:3, 3] for T in T_base_tcp])
    chord = p[-1] - p[0]
    length = float(np.linalg.norm(chord))
    if length < min_length_m:
        return False
    R0 = T_base_tcp[0][:3, :3]
    w = pin.log3(R0.T @ T_base_tcp[-1][:3, :3])
    if length > _POINT_TURN_M:
        s = np.clip((p - p[0]) @ chord / length**2, 0.0, 1.0)
    else:
        ww = float(w @ w)
        if ww < 1e-12:
            return False  # the TCP does not move: a joint move handles it
        s = np.clip([pin.log3(R0.T @ T[:3, :3]) @ w / ww for T in T_base_tcp], 0.0, 1.0)
    if np.max(np.linalg.norm(p - (p[0] + s[:, None] * chord), axis=1)) > TCP_LINE_TOL_M:
        return False
    return all(np.linalg.norm(pin.log3((R0 @ pin.exp3(si * w)).T @ T[:3, :3]))
               <= TCP_LINE_TOL_RAD for si, T in zip(s, T_base_tcp))
