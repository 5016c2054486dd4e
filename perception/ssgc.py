"""SSGC-Seg, SoftMax segmentation (paper eq. 1–2): closed-set class scores → foreground.

Classes are 0-based (docs/PERCEPTION_CONTRACTS.md): column 0 of the semantic SoftMax is the
background (the paper's class 1), columns 1..M−1 are the trained object classes. An object
of a class the network never saw still takes most of its probability mass away from the
background, so the best object class stands for "some object" whatever that class is.
"""

from __future__ import annotations

import numpy as np

from perception.errors import InvalidInput, checked_points


def _checked_sem_prob(sem_prob: np.ndarray) -> np.ndarray:
    s = np.asarray(sem_prob)
    if s.ndim != 2 or s.shape[1] < 2:
        raise InvalidInput(f"sem_prob must be (N, M) with M ≥ 2 (background + ≥ 1 object class), "
                           f"got shape {s.shape}")
    s = checked_points(s, s.shape[1], "sem_prob")
    if np.any(s < 0.0) or np.any(s > 1.0):
        raise InvalidInput("sem_prob must hold SoftMax values in [0, 1]")
    return s


def binary_scores(sem_prob: np.ndarray) -> np.ndarray:
    """Eq. 1: S_b = [S[:, 0], max(S[:, 1:])], (N, 2) background / foreground scores.

    The max-pool over the object classes makes the foreground score class-agnostic."""
    s = _checked_sem_prob(sem_prob)
    return np.stack([s[:, 0], s[:, 1:].max(axis=1)], axis=1)


def foreground_mask(sem_prob: np.ndarray) -> np.ndarray:
    """Eq. 2: P_b = argmax(S_b) per point; True (P_b = 1) marks a foreground point.

    A tie goes to the background (argmax takes the first index), so a point the network is
    undecided about is not grasped."""
    return np.argmax(binary_scores(sem_prob), axis=1) == 1
