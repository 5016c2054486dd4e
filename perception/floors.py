"""Container floors the foreground mask leaves out (method `cdrgp`).

On real frames the network marks the floor and lower inner wall of a bowl or a cup as
background: seen from above they are a flat or gently curved surface a few millimetres
over the table, as the table is. The bowl then comes out as its rim and a part of its wall,
or in two instances on either side of the hole (README, "Container floors"). Such voxels
lie above the table yet inside the top view of the instance around them, which no table
voxel does, so `fill_floors` gives them to that instance."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from perception.contact import inside_hull
from perception.types import TablePlane

# A floor lies at least this far below the top of the instance around it (a container's
# wall rises higher over its floor). Structure the network marks as background (cables,
# base plates) lies at about the height of an instance found on it, so such an instance
# does not grow over the rest of it (twins: 2.0 cm cost that AP50 on blocks, 1.0 cm not).
WALL_RISE_M = 0.01


def fill_floors(voxels: np.ndarray, fg: np.ndarray, proposals: list[np.ndarray],
                plane: TablePlane, min_height_m: float) -> list[np.ndarray]:
    """`proposals` (voxel indices), each with the background voxels it encloses added:
    those more than `min_height_m` above `plane`, at least WALL_RISE_M below the proposal's
    highest voxel, and inside its top-view convex hull. A voxel inside several hulls goes to the
    first (proposals come in clustering order). `min_height_m` ≤ 0 leaves them as they are."""
    if min_height_m <= 0 or not proposals:
        return proposals
    bg = np.flatnonzero(~np.asarray(fg, dtype=bool))
    h = plane.height_above(voxels[bg])
    above = h > min_height_m
    cand, h_cand = bg[above], h[above]
    xy_cand = voxels[cand, :2]
    free = np.ones(len(cand), dtype=bool)
    out = []
    for members in proposals:
        if len(members) < 4:  # a speck encloses nothing
            out.append(members)
            continue
        xy = voxels[members, :2]
        near = free & np.all((xy_cand >= xy.min(axis=0)) & (xy_cand <= xy.max(axis=0)), axis=1)
        near &= h_cand <= plane.height_above(voxels[members]).max() - WALL_RISE_M
        if not np.any(near):
            out.append(members)
            continue
        try:
            hull = ConvexHull(xy)
        except QhullError:  # the instance is a line in top view: it encloses nothing
            out.append(members)
            continue
        near = np.flatnonzero(near)
        inside = near[inside_hull(hull, xy_cand[near])]
        free[inside] = False
        out.append(np.concatenate([members, cand[inside]]) if len(inside) else members)
    return out
