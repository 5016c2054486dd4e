"""Motion-planning errors."""

from __future__ import annotations


class MotionError(Exception):
    """Base of every motion error."""


class IKFailed(MotionError):
    """No joint solution reaches the pose within tolerance; carries the best residual."""

    def __init__(self, message: str, position_error_m: float, rotation_error_rad: float):
        super().__init__(
            f"{message} (residual {position_error_m:.2e} m, {rotation_error_rad:.2e} rad)"
        )
        self.position_error_m = position_error_m
        self.rotation_error_rad = rotation_error_rad


class PlanningFailed(MotionError):
    """A trajectory could not be planned (generator error, IK gap, discontinuity)."""
