"""Perception errors: bad input is reported by a specific exception, never skipped silently."""

from __future__ import annotations

import numpy as np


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


class InvalidCheckpoint(InvalidInput):
    """A network checkpoint is missing, unreadable, of another format, or does not fit."""


def checked_points(p, dims: int, what: str) -> np.ndarray:
    """`p` as a float (N, dims) array with N > 0 and only finite values, or a specific error."""
    arr = np.asarray(p, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != dims:
        raise InvalidInput(f"{what} must be (N, {dims}), got shape {arr.shape}")
    if len(arr) == 0:
        raise EmptyCloud(f"{what}: no points")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InvalidInput(f"{what}: {int(bad.sum())} of {len(arr)} points hold NaN/inf")
    return arr
