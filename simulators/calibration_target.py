"""Twin of the hand-eye calibration target: a matte sphere fixed to the flange.

The sphere is a world object that the SimContext carries as its held object
(`T_tcp_held` = the centre's offset in the TCP frame), so `SimContext.set_tcp` moves it
with the arm and the camera twin renders it as it renders a grasped object; nothing else
in the twins changes. Calibration runs on a cleared table, so mounting the target removes
the scene's graspable objects (the table, fixture and bin stay).

`perturbed_mount` gives the twin's "true" camera pose when a test moves it away from the
configured hand-eye calibration, so calibration has something to find.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from simulators.context import SimContext
from simulators.geometry import TriMesh, outward
from simulators.shapes import lathe
from simulators.world import SimObject

TARGET_KIND = "calibration_sphere"
TARGET_COLOR_RGB = (225, 225, 220)  # matte off-white
_SEGMENTS = 96  # around the axis: the facets lie within 0.06 % of the radius of the sphere
_ARCS = 48  # pole to pole


def sphere_mesh(radius_m: float) -> TriMesh:
    """Closed, outward-oriented sphere mesh centred on its frame's origin."""
    phi = np.linspace(0.0, np.pi, _ARCS + 1)
    profile = np.column_stack([radius_m * np.sin(phi), -radius_m * np.cos(phi)])
    profile[[0, -1], 0] = 0.0  # exact poles
    return outward(lathe(profile, segments=_SEGMENTS))


def mount_sphere(sim: SimContext, radius_m: float, c_tcp_m: np.ndarray) -> SimObject:
    """Fix a sphere of `radius_m` with its centre at `c_tcp_m` (TCP frame) to the flange
    of the simulated arm, on a table cleared of objects; returns the sphere's object."""
    mesh = sphere_mesh(radius_m)
    T_tcp_centre = np.eye(4)
    T_tcp_centre[:3, 3] = np.asarray(c_tcp_m, dtype=float)
    with sim.lock:
        target = SimObject(obj_id=0, kind=TARGET_KIND, seen=False, vertices_obj=mesh.vertices,
                           triangles=mesh.triangles, T_base_obj=sim.T_base_tcp @ T_tcp_centre,
                           color_rgb=TARGET_COLOR_RGB, on_table=False)
        sim.world.objects = [target]
        sim.held_obj_id, sim.T_tcp_held = target.obj_id, T_tcp_centre
        sim.slip_above_z_m = None  # bolted on: it never slips
        sim.world.touch()
    return target


def perturbed_mount(T_base_cam: np.ndarray, translation_m: float, angle_rad: float,
                    rng: np.random.Generator) -> np.ndarray:
    """T_base_cam moved by exactly `translation_m` along a random direction and turned by
    exactly `angle_rad` about a random axis through the camera centre."""
    direction, axis = (v / np.linalg.norm(v) for v in rng.standard_normal((2, 3)))
    T = np.array(T_base_cam, dtype=float)
    T[:3, :3] = Rotation.from_rotvec(angle_rad * axis).as_matrix() @ T[:3, :3]
    T[:3, 3] += translation_m * direction
    return T
