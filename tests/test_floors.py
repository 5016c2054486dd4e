"""perception.floors: a container's floor that the foreground mask left out joins the
container; the table around it and structure at an instance's own height do not."""

import numpy as np
import pytest

from cell.evaluate import perception_params
from cell.config import load_system
from perception.floors import fill_floors
from perception.types import TablePlane

TABLE = TablePlane(np.array([0.0, 0.0, 1.0]), 0.0)
PITCH = 0.005


def _grid(radius_m: float) -> np.ndarray:
    r = np.arange(-radius_m, radius_m + PITCH / 2, PITCH)
    xy = np.stack(np.meshgrid(r, r), axis=-1).reshape(-1, 2)
    return xy[np.linalg.norm(xy, axis=1) <= radius_m]


def _bowl_scene():
    """A bowl seen from above: its wall (a ring, 12–40 mm high) is foreground, its floor
    (6 mm high, inside the ring) and the table around it (0 mm) are background."""
    xy = _grid(0.08)
    d = np.linalg.norm(xy, axis=1)
    wall, floor, table = (d >= 0.035) & (d <= 0.05), d < 0.035, d > 0.05
    z = np.where(wall, 0.012 + 0.028 * (d - 0.035) / 0.015, np.where(floor, 0.006, 0.0))
    voxels = np.column_stack([xy, z])
    return voxels, wall, floor, table


def test_floor_inside_the_wall_joins_it_and_the_table_does_not():
    voxels, wall, floor, table = _bowl_scene()
    [filled] = fill_floors(voxels, wall, [np.flatnonzero(wall)], TABLE, 0.005)
    got = np.zeros(len(voxels), dtype=bool)
    got[filled] = True
    assert np.all(got[wall])
    assert np.count_nonzero(got & floor) >= 0.9 * np.count_nonzero(floor)
    assert not np.any(got & table)


def test_off_below_the_height_and_at_the_instance_own_height():
    voxels, wall, floor, _ = _bowl_scene()
    members = np.flatnonzero(wall)
    assert fill_floors(voxels, wall, [members], TABLE, 0.0)[0] is members  # off
    # a floor lower than the minimum height stays out (it could be table noise)
    assert len(fill_floors(voxels, wall, [members], TABLE, 0.007)[0]) == len(members)
    # a cable-like instance 10-14 mm high over background of its own height: nothing joins
    low = voxels.copy()
    low[wall, 2] = 0.010 + 0.004 * (low[wall, 2] - 0.012) / 0.028
    low[floor, 2] = 0.012
    assert len(fill_floors(low, wall, [members], TABLE, 0.005)[0]) == len(members)


def test_a_voxel_goes_to_one_instance_only():
    voxels, wall, floor, _ = _bowl_scene()
    members = np.flatnonzero(wall)
    first, second = fill_floors(voxels, wall, [members, members.copy()], TABLE, 0.005)
    assert len(first) > len(members) and len(second) == len(members)


def test_the_height_may_be_zero_but_not_negative():
    cfg = load_system("configs/system2.yaml")
    assert perception_params(cfg, {"floor_min_height_m": "0"}).floor_min_height_m == 0.0
    with pytest.raises(ValueError, match="floor_min_height_m"):
        perception_params(cfg, {"floor_min_height_m": "-0.001"})
