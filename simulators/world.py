"""The tabletop world shared by all device twins: table, fixtures and objects as meshes.

Base frame = robot base frame. The table top is approximately the plane z = 0 (slightly
tilted per scene); objects rest on it or on each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simulators.realism import Realism, Surface


@dataclass
class SimObject:
    """A rigid object: a triangle mesh in its own frame and its pose `T_base_obj`."""

    obj_id: int
    kind: str  # e.g. "block_50x25x25", "cylinder", "torus", "long_can"
    seen: bool  # True for the training classes (rectangular blocks)
    vertices_obj: np.ndarray  # (V, 3) float64, metres, object frame
    triangles: np.ndarray  # (F, 3) int32
    T_base_obj: np.ndarray  # (4, 4)
    color_rgb: tuple[int, int, int] = (200, 80, 60)
    slippery: bool = False  # smooth surfaces (the long can) slip out of the gripper
    on_table: bool = True  # False once carried away (picked) or held by the gripper
    # Realism (simulators/realism.py): a colour function of the object-frame surface point
    # (print, table texture) the camera twin paints instead of color_rgb, and the
    # specular reflectance its sensor artefacts read (0: matte).
    surface: Surface | None = None
    gloss: float = 0.0

    def vertices_base(self) -> np.ndarray:
        return self.vertices_obj @ self.T_base_obj[:3, :3].T + self.T_base_obj[:3, 3]


@dataclass
class World:
    """Objects on the table plus static structure (table slab, fixtures outside the box)."""

    table_normal: np.ndarray  # unit normal of the (tilted) table top, base frame
    table_point: np.ndarray  # a point on the table top, base frame
    static: list[SimObject] = field(default_factory=list)  # table slab, fixture, edge
    objects: list[SimObject] = field(default_factory=list)  # graspable objects
    seed: int = 0
    scenario: int = 0
    version: int = 0  # bumped on every geometry change so renderers can rebuild
    realism: Realism = Realism.OFF  # what make_world applied; the camera twin reads .sensor

    def table_height_at(self, x: float, y: float) -> float:
        """z of the table top below (x, y)."""
        n, p = self.table_normal, self.table_point
        return float(p[2] - (n[0] * (x - p[0]) + n[1] * (y - p[1])) / n[2])

    def objects_on_table(self) -> list[SimObject]:
        return [o for o in self.objects if o.on_table]

    def get(self, obj_id: int) -> SimObject:
        for o in self.objects:
            if o.obj_id == obj_id:
                return o
        raise KeyError(obj_id)

    def touch(self) -> None:
        self.version += 1
