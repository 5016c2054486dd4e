"""SSGC-Seg SoftMax segmentation: eq. 1 (binary scores) and eq. 2 (foreground)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.errors import EmptyCloud, InvalidInput
from perception.ssgc import binary_scores, foreground_mask

# Rows: background wins; an object class wins; the object mass is spread over classes
# so no single object class beats the background, but their best does not either; a
# point sure of class 3 (an "unseen" object still takes mass from background).
S = np.array([[0.70, 0.10, 0.10, 0.10],
              [0.20, 0.60, 0.10, 0.10],
              [0.40, 0.25, 0.20, 0.15],
              [0.05, 0.05, 0.10, 0.80]])


def test_eq1_background_and_best_object_class():
    np.testing.assert_allclose(binary_scores(S), [[0.70, 0.10], [0.20, 0.60], [0.40, 0.25],
                                                  [0.05, 0.80]])


def test_eq2_argmax_of_the_binary_scores():
    assert foreground_mask(S).tolist() == [False, True, False, True]


def test_spread_object_mass_is_not_summed():
    # 0.6 of object mass in total, but max-pooling (eq. 1) keeps 0.25 < 0.4: background.
    assert not foreground_mask(S[2:3])[0]


def test_tie_goes_to_background():
    assert foreground_mask(np.array([[0.5, 0.5]])).tolist() == [False]


@pytest.mark.parametrize("bad", [np.zeros((3,)), np.zeros((3, 1)), np.full((2, 3), np.nan),
                                 np.array([[1.5, -0.5]])])
def test_bad_scores_raise_invalid_input(bad):
    with pytest.raises(InvalidInput):
        foreground_mask(bad)


def test_no_points_raise_empty_cloud():
    with pytest.raises(EmptyCloud):
        binary_scores(np.zeros((0, 4)))
