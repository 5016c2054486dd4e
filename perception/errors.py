"""Perception errors: bad input is reported by a specific exception, never skipped silently."""

from __future__ import annotations


class PerceptionError(Exception):
    """Base of every perception error."""


class InvalidInput(PerceptionError):
    """An array has the wrong shape or dtype, holds NaN/inf, or a parameter is out of range."""


class EmptyCloud(PerceptionError):
    """There are no points to work on (empty input, or nothing left inside the workspace)."""


class PlaneNotFound(PerceptionError):
    """No near-horizontal plane with enough support was found for the table top."""


class NoGraspFound(PerceptionError):
    """The instance does not fit between the jaws in any considered orientation."""

    def __init__(self, message: str, width_m: float, max_width_m: float):
        super().__init__(message)
        self.width_m = width_m  # narrowest extent across the jaws that was measured
        self.max_width_m = max_width_m  # widest extent the gripper accepts (opening − margin)
