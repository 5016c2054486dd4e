"""Jerk-limited joint trajectories from ruckig, sampled at a fixed period (SI units).

Every segment starts and ends at rest. The community build of ruckig has no intermediate
waypoints, so a motion through several poses is planned as one segment per leg and the
segments are chained (`chain` → motion.types.Plan).

- `plan_joint_move`: ruckig on all six joints, phase-synchronised (a straight line in joint
  space where ruckig can, otherwise time-synchronised).
- `plan_linear_move`: a straight TCP line (position interpolated, orientation slerped),
  timed by a 1-DOF ruckig profile on the path parameter s ∈ [0, 1]; IK at every sample
  seeded by the previous one, joint velocities/accelerations by finite differences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from motion.errors import IKFailed, PlanningFailed
from motion.ik import solve_ik
from motion.robot import N_JOINTS, RobotModel
from motion.types import JointLimits, JointTrajectory, Plan

DEFAULT_DT_S = 0.008
MAX_JOINT_STEP_RAD = 0.1  # per sample; more means IK switched branch (or a singularity)
MAX_GRID_STEP_RAD = 0.3  # per path-grid step (≤ 5 mm / ≤ 0.02 rad of TCP motion)
MAX_LINEAR_DURATION_S = 60.0  # slower than this means the line grazes a singularity
CHAIN_TOL_RAD = 1e-6
SAME_PLACE_RAD = 1e-7  # a joint move shorter than this on every joint is no move
_GRID_STEP_M = 0.005
_GRID_STEP_RAD = 0.02
_BOUND_MARGIN = 0.9  # headroom for the path-grid estimate of dq/ds
_RESCALE_TRIES = 5
# Sample IK tighter than the default so finite-difference accelerations stay clean.
_SAMPLE_POS_TOL_M = 1e-8
_SAMPLE_ROT_TOL_RAD = 1e-7
_OK = (Result.Working, Result.Finished)


def plan_joint_move(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    limits: JointLimits,
    dt_s: float = DEFAULT_DT_S,
    label: str = "",
) -> JointTrajectory:
    """Time-optimal jerk-limited move from rest at q_start to rest at q_goal."""
    q_start = _joint_vector(q_start, "start", label)
    q_goal = _joint_vector(q_goal, "goal", label)
    _check_dt(dt_s)
    for name, q in (("start", q_start), ("goal", q_goal)):
        bad = np.flatnonzero((q < limits.lower_rad - 1e-9) | (q > limits.upper_rad + 1e-9))
        if bad.size:
            j = int(bad[0])
            raise PlanningFailed(
                f"{_name(label)}: {name} joint {j + 1} = {q[j]:.3f} rad outside "
                f"[{limits.lower_rad[j]:.3f}, {limits.upper_rad[j]:.3f}]"
            )
    # The move is the joint-space line q = q_start + s·Δq, timed by a jerk-limited profile
    # of s ∈ [0, 1] whose limits are the tightest joint's limit / |Δq_j|: the shape a
    # controller's joint move has (the vendor drivers send it as one). Ruckig's own
    # phase synchronisation gives up on some moves and bends the path.
    delta = q_goal - q_start
    moving = np.abs(delta) > 0.0
    if np.max(np.abs(delta)) < SAME_PLACE_RAD:  # already there: nothing to time
        zero = np.zeros((1, N_JOINTS))
        return JointTrajectory(np.zeros(1), q_goal[None, :].copy(), zero, zero.copy(), label)
    span = np.abs(delta[moving])
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity = [float(np.min(np.asarray(limits.velocity_rad_s)[moving] / span))]
    inp.max_acceleration = [float(np.min(np.asarray(limits.acceleration_rad_s2)[moving] / span))]
    inp.max_jerk = [float(np.min(np.asarray(limits.jerk_rad_s3)[moving] / span))]
    profile = _calculate(inp, label)
    t = _sample_times(profile.duration, dt_s)
    s_samples = np.array([[v[0] for v in profile.at_time(float(ti))] for ti in t])  # s, ṡ, s̈
    q = q_start + s_samples[:, :1] * delta
    q[-1] = q_goal  # exact goal despite float round-off in the profile
    return JointTrajectory(t_s=t, q_rad=q, qd_rad_s=s_samples[:, 1:2] * delta,
                           qdd_rad_s2=s_samples[:, 2:3] * delta, label=label)


def plan_linear_move(
    model: RobotModel,
    q_start: np.ndarray,
    T_base_goal: np.ndarray,
    limits: JointLimits,
    max_speed_m_s: float,
    dt_s: float = DEFAULT_DT_S,
    label: str = "",
) -> JointTrajectory:
    """TCP straight line from fk(q_start) to T_base_goal (tcp pose in base), at rest at both
    ends, TCP speed ≤ max_speed_m_s and joint velocities/accelerations within `limits`.

    Raises PlanningFailed on an IK failure along the line, a joint jump, or a line that
    would need to crawl through a singularity."""
    q_start = _joint_vector(q_start, "start", label)
    _check_dt(dt_s)
    if not max_speed_m_s > 0:
        raise ValueError(f"max_speed_m_s must be positive, got {max_speed_m_s}")
    path = _LinePath(model.fk(q_start), np.asarray(T_base_goal, dtype=float))
    if path.length_m < 1e-9 and path.angle_rad < 1e-9:
        return plan_joint_move(q_start, q_start, limits, dt_s, label)

    n_grid = 1 + max(8, int(np.ceil(path.length_m / _GRID_STEP_M)),
                     int(np.ceil(path.angle_rad / _GRID_STEP_RAD)))
    s_grid = np.linspace(0.0, 1.0, n_grid)
    q_grid = _ik_along(model, path, s_grid, q_start, MAX_GRID_STEP_RAD, label)
    dq_ds = np.gradient(q_grid, s_grid, axis=0)
    d2q_ds2 = np.gradient(dq_ds, s_grid, axis=0)
    v_s, a_s, j_s = _path_limits(path, limits, max_speed_m_s, dq_ds, d2q_ds2)

    for _ in range(_RESCALE_TRIES):
        if 1.0 / v_s > MAX_LINEAR_DURATION_S:
            raise PlanningFailed(
                f"{_name(label)}: line needs path speed {v_s:.2e}/s; it passes too close "
                "to a singularity"
            )
        inp = InputParameter(1)
        inp.current_position, inp.target_position = [0.0], [1.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_s], [a_s], [j_s]
        profile = _calculate(inp, label)
        t = _sample_times(profile.duration, dt_s)
        s = np.clip([profile.at_time(float(ti))[0][0] for ti in t], 0.0, 1.0)
        s[-1] = 1.0
        q = _ik_along(model, path, s, q_start, MAX_JOINT_STEP_RAD, label)
        qd = np.gradient(q, t, axis=0)
        qd[0] = qd[-1] = 0.0  # the profile is at rest at both ends
        qdd = np.gradient(qd, t, axis=0)
        over_v = float(np.max(np.abs(qd) / limits.velocity_rad_s))
        over_a = float(np.max(np.abs(qdd) / limits.acceleration_rad_s2))
        if over_v <= 1.0 and over_a <= 1.0:
            return JointTrajectory(t_s=t, q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd, label=label)
        # Slowing time by k scales velocity by 1/k, acceleration 1/k², jerk 1/k³.
        k = 1.05 * max(over_v, np.sqrt(over_a))
        v_s, a_s, j_s = v_s / k, a_s / k**2, j_s / k**3
    raise PlanningFailed(
        f"{_name(label)}: joint limits still exceeded after {_RESCALE_TRIES} slower replans "
        f"(velocity ×{over_v:.2f}, acceleration ×{over_a:.2f} of the limit)"
    )


def chain(segments: Sequence[JointTrajectory]) -> Plan:
    """A Plan of segments that each start where the previous one ended."""
    for i in range(1, len(segments)):
        gap = float(np.max(np.abs(segments[i].q_rad[0] - segments[i - 1].q_rad[-1])))
        if gap > CHAIN_TOL_RAD:
            raise PlanningFailed(
                f"{_name(segments[i].label)} starts {gap:.2e} rad away from the end "
                f"of {_name(segments[i - 1].label)}"
            )
    return Plan(segments=list(segments))


class _LinePath:
    """TCP pose along the line: p(s) = p0 + s·(p1 − p0), R(s) = R0·exp(s·log(R0ᵀR1))."""

    def __init__(self, T_base_start: np.ndarray, T_base_goal: np.ndarray) -> None:
        self.p0 = T_base_start[:3, 3]
        self.dp = T_base_goal[:3, 3] - self.p0
        self.R0 = T_base_start[:3, :3]
        self.w = pin.log3(self.R0.T @ T_base_goal[:3, :3])
        self.length_m = float(np.linalg.norm(self.dp))
        self.angle_rad = float(np.linalg.norm(self.w))

    def pose(self, s: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R0 @ pin.exp3(s * self.w)
        T[:3, 3] = self.p0 + s * self.dp
        return T


def _ik_along(
    model: RobotModel,
    path: _LinePath,
    s_values: np.ndarray,
    q_start: np.ndarray,
    max_step_rad: float,
    label: str,
) -> np.ndarray:
    """IK at each s (s_values[0] must be 0 → q_start), seeded by the previous solution."""
    q = np.empty((len(s_values), N_JOINTS))
    q[0] = q_start
    for i in range(1, len(s_values)):
        try:
            # No restarts: a restart could land on another branch of the arm.
            q[i] = solve_ik(model, path.pose(float(s_values[i])), q[i - 1], restarts=0,
                            position_tol_m=_SAMPLE_POS_TOL_M,
                            rotation_tol_rad=_SAMPLE_ROT_TOL_RAD)
        except IKFailed as exc:
            raise PlanningFailed(
                f"{_name(label)}: IK failed at s={s_values[i]:.3f} of the line: {exc}"
            ) from exc
        step = np.abs(q[i] - q[i - 1])
        if np.max(step) > max_step_rad:
            j = int(np.argmax(step))
            raise PlanningFailed(
                f"{_name(label)}: joint {j + 1} jumps {step[j]:.3f} rad at s={s_values[i]:.3f} "
                "of the line (IK branch switch or singularity)"
            )
    return q


def _path_limits(
    path: _LinePath,
    limits: JointLimits,
    max_speed_m_s: float,
    dq_ds: np.ndarray,
    d2q_ds2: np.ndarray,
) -> tuple[float, float, float]:
    """Velocity, acceleration and jerk limits for s(t) that keep the joints within limits.

    With q̇ = q'ṡ and q̈ = q''ṡ² + q's̈: ṡ is bounded by the TCP speed and by v_max/|q'|,
    and by √(½a_max/|q''|) so the centripetal term takes at most half the acceleration
    budget; s̈ gets the rest. Jerk gets half the joint jerk budget through q'."""
    q1 = np.max(np.abs(dq_ds), axis=0) + 1e-9
    q2 = np.max(np.abs(d2q_ds2), axis=0) + 1e-9
    vmax, amax, jmax = (np.asarray(a, dtype=float) for a in
                        (limits.velocity_rad_s, limits.acceleration_rad_s2, limits.jerk_rad_s3))
    v_s = min(
        max_speed_m_s / max(path.length_m, 1e-12),
        _BOUND_MARGIN * float(np.min(vmax / q1)),
        _BOUND_MARGIN * float(np.min(np.sqrt(0.5 * amax / q2))),
    )
    a_s = _BOUND_MARGIN * float(np.min((amax - q2 * v_s**2) / q1))
    j_s = _BOUND_MARGIN * float(np.min(0.5 * jmax / q1))
    return v_s, a_s, j_s


def _calculate(inp: InputParameter, label: str) -> Trajectory:
    traj = Trajectory(inp.degrees_of_freedom)
    try:
        result = Ruckig(inp.degrees_of_freedom).calculate(inp, traj)
    except RuckigError as exc:  # raised for invalid input (e.g. non-positive limits)
        raise PlanningFailed(f"{_name(label)}: ruckig rejected the input: {exc}") from exc
    if result not in _OK:
        raise PlanningFailed(f"{_name(label)}: ruckig failed with {result.name}")
    return traj


def _sample_times(duration_s: float, dt_s: float) -> np.ndarray:
    """0, dt, 2·dt, … and the exact end time (the last interval is ≤ dt)."""
    t = np.arange(0.0, duration_s, dt_s)
    if len(t) > 1 and duration_s - t[-1] < 1e-6:
        t = t[:-1]
    return np.append(t, duration_s) if duration_s > 0 else np.zeros(1)


def _joint_vector(q: np.ndarray, what: str, label: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
        raise PlanningFailed(f"{_name(label)}: {what} must be {N_JOINTS} finite joint angles")
    return q


def _check_dt(dt_s: float) -> None:
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")


def _name(label: str) -> str:
    return f"segment {label!r}" if label else "segment"
