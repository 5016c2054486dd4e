"""Inverse kinematics: damped least squares (Levenberg–Marquardt) on the SE(3) log error.

Each attempt iterates dq = -J⁺ e with e = log6(T_tcp_target in the current TCP frame),
J = d e/dq = -Jlog6(e)·J_tcp_local, steps capped at MAX_STEP_RAD and q clamped to the
joint limits after every step. The seed is tried first (its converged solution continues
the seed's branch and is returned directly); otherwise deterministic random restarts run
and the converged solution nearest the seed wins. Joints whose range spans more than 2π
are moved by whole turns to the equivalent angle nearest the seed (within limits).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from motion.errors import IKFailed
from motion.robot import RobotModel

POSITION_TOL_M = 1e-5
ROTATION_TOL_RAD = 1e-4
TWO_PI = 2.0 * np.pi
MAX_STEP_RAD = 0.5  # largest joint change of one LM step


def solve_ik(
    model: RobotModel,
    T_base_tcp_target: np.ndarray,
    q_seed: np.ndarray,
    *,
    position_tol_m: float = POSITION_TOL_M,
    rotation_tol_rad: float = ROTATION_TOL_RAD,
    max_iterations: int = 100,
    restarts: int = 12,
    rng_seed: int = 0,
) -> np.ndarray:
    """Joint positions (rad) that put the TCP at `T_base_tcp_target`, nearest `q_seed`.

    A seed just outside the limits (an encoder reading at a limit) is clamped for the
    search. Raises IKFailed with the best residual when no attempt converges.
    """
    q_seed = np.asarray(q_seed, dtype=float)
    target = pin.SE3(np.asarray(T_base_tcp_target, dtype=float))
    lower, upper = model.limits.lower_rad, model.limits.upper_rad
    best_residual = (np.inf, np.inf)

    def attempt(q0: np.ndarray) -> np.ndarray | None:
        nonlocal best_residual
        q, residual = _converge(model, target, q0, position_tol_m, rotation_tol_rad,
                                max_iterations)
        if q is None:
            if sum(residual) < sum(best_residual):
                best_residual = residual
            return None
        return nearest_equivalent(q, q_seed, lower, upper)

    q = attempt(np.clip(q_seed, lower, upper))
    if q is not None:
        return q
    rng = np.random.default_rng(rng_seed)
    # Restarts cover one turn per joint; the ±2π shift afterwards reaches the rest.
    lo, hi = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    solutions = [s for s in (attempt(rng.uniform(lo, hi)) for _ in range(restarts))
                 if s is not None]
    if not solutions:
        raise IKFailed(f"no IK solution for {model.spec.name} after {restarts + 1} attempts",
                       *best_residual)
    return min(solutions, key=lambda s: float(np.sum((s - q_seed) ** 2)))


def _converge(
    model: RobotModel,
    target: pin.SE3,
    q: np.ndarray,
    position_tol_m: float,
    rotation_tol_rad: float,
    max_iterations: int,
) -> tuple[np.ndarray | None, tuple[float, float]]:
    """One LM attempt from q: (solution or None, (position error m, rotation error rad))."""
    lower, upper = model.limits.lower_rad, model.limits.upper_rad
    for iteration in range(max_iterations + 1):
        T, J_local = model.tcp_pose_and_local_jacobian(q)
        T_tcp_target = T.actInv(target)
        pos_err = float(np.linalg.norm(target.translation - T.translation))
        rot_err = float(np.linalg.norm(pin.log3(T_tcp_target.rotation)))
        if pos_err <= position_tol_m and rot_err <= rotation_tol_rad:
            return q, (pos_err, rot_err)
        if iteration == max_iterations:
            break
        e = pin.log6(T_tcp_target).vector
        J = -pin.Jlog6(T_tcp_target.inverse()) @ J_local
        # Damping grows with the error: far from the target steps stay tame, near it the
        # step is Gauss–Newton (quadratic convergence); the floor handles singularities.
        lam = 1e-6 + 1e-3 * float(e @ e)
        dq = -J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
        # A trust region: the linearisation is poor far away (rotation errors near π).
        largest = float(np.max(np.abs(dq)))
        if largest > MAX_STEP_RAD:
            dq *= MAX_STEP_RAD / largest
        q = np.clip(q + dq, lower, upper)
    return None, (pos_err, rot_err)


def nearest_equivalent(
    q: np.ndarray, q_ref: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """q with each joint moved by whole turns to the in-limit copy nearest q_ref."""
    candidates = q + TWO_PI * np.arange(-2, 3)[:, None]  # (5, 6); row 2 is q itself
    distance = np.abs(candidates - q_ref)
    distance[(candidates < lower) | (candidates > upper)] = np.inf
    return candidates[np.argmin(distance, axis=0), np.arange(q.size)]
