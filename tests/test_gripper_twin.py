"""Gripper twin: what closing the jaws catches, placing, dropping, timeouts."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hal.errors import DeviceTimeout, NotConnected
from hal.registry import driver_class
from hal.specs import GripperSpec
from simulators.context import SimContext
from simulators.gripper_twin import SimGripper
from simulators.world import SimObject, World

SPEC = GripperSpec(model="robotiq_2f85", max_opening_m=0.085, min_width_m=0.002,
                   finger_depth_m=0.038, finger_width_m=0.022, finger_thickness_m=0.008,
                   close_time_s=0.7)
# Box triangles (outward), corners indexed by the bits (x, y, z) of their signs.
_BOX_TRIANGLES = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                           [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]],
                          dtype=np.int32)


def make_box(obj_id: int, sx: float, sy: float, sz: float, x: float, y: float,
             yaw: float = 0.0, slippery: bool = False) -> SimObject:
    """Box with its origin at the centre of its footprint, standing on z = 0."""
    bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=float)
    vertices = (bits - [0.5, 0.5, 0.0]) * [sx, sy, sz]
    T = np.eye(4)
    T[:3, :3] = _rot_z(yaw)
    T[:3, 3] = [x, y, 0.0]
    return SimObject(obj_id, f"box_{sx}x{sy}x{sz}", True, vertices, _BOX_TRIANGLES.copy(), T,
                     slippery=slippery)


def _rot_z(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def tcp_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """Top-down TCP: tool z down, jaws closing along (cos yaw, sin yaw, 0)."""
    T = np.eye(4)
    T[:3, :3] = _rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def make_gripper(*objects: SimObject, speed_factor: float = float("inf"),
                 spec: GripperSpec = SPEC) -> tuple[SimGripper, SimContext]:
    world = World(table_normal=np.array([0.0, 0.0, 1.0]), table_point=np.zeros(3),
                  objects=list(objects))
    sim = SimContext(world, speed_factor=speed_factor,
                     place_region_min_m=np.array([0.12, -0.55, -0.05]),
                     place_region_max_m=np.array([0.38, -0.29, 0.30]))
    gripper = SimGripper(spec, {"port": "/dev/ttyUSB0"}, sim)
    gripper.connect()
    return gripper, sim


GRASP_Z = 0.019 + 0.003  # pad centre: fingertips 3 mm above the table


def test_sim_gripper_is_the_registered_sim_driver():
    assert driver_class("gripper", "sim") is SimGripper


def test_catches_a_box_centred_between_the_jaws():
    box = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z, np.pi / 2))  # close across the 25 mm side
    version, t0 = sim.world.version, sim.sim_time_s
    result = gripper.close_jaws()
    assert result.caught, gripper.last_reason
    assert result.width_m == pytest.approx(0.025, abs=0.001)
    assert gripper.width_m() == result.width_m
    assert sim.held_obj_id == 1 and not box.on_table and sim.world.version > version
    # the jaws stop on the box: the 60 mm of stroke from open to 25 mm, not the full one
    travel = (SPEC.max_opening_m - result.width_m) / SPEC.max_opening_m
    assert sim.sim_time_s == pytest.approx(t0 + travel * SPEC.close_time_s)
    lifted = tcp_pose(0.40, 0.0, GRASP_Z + 0.10, np.pi / 2)
    sim.set_tcp(lifted)  # the held object travels with the TCP
    assert box.T_base_obj[2, 3] == pytest.approx(0.10)
    np.testing.assert_allclose(np.linalg.inv(lifted) @ box.T_base_obj, sim.T_tcp_held)


def test_misses_an_off_centre_box_and_closes_fully():
    box = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    sim.set_tcp(tcp_pose(0.40, 0.010, GRASP_Z, np.pi / 2))  # 10 mm > 30 % of 25 mm
    result = gripper.close_jaws()
    assert not result.caught and result.width_m == 0.0 and gripper.width_m() == 0.0
    assert "off-centre" in gripper.last_reason and "across the jaws" in gripper.last_reason
    assert sim.held_obj_id is None and box.on_table


def test_misses_when_gripping_a_long_box_far_from_its_middle():
    box = make_box(1, 0.075, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    sim.set_tcp(tcp_pose(0.42, 0.0, GRASP_Z, np.pi / 2))  # 20 mm along the jaws
    assert not gripper.close_jaws().caught
    assert "along the jaws" in gripper.last_reason


def test_misses_when_a_finger_lands_on_a_neighbour():
    target = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    neighbour = make_box(2, 0.050, 0.025, 0.025, 0.40, 0.058)  # under the +y finger pad
    gripper, sim = make_gripper(target, neighbour)
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z, np.pi / 2))
    assert not gripper.close_jaws().caught
    assert gripper.last_reason == "finger hits object 2"
    # The same grasp with the neighbour 2 cm further away succeeds.
    neighbour.T_base_obj[1, 3] = 0.078
    gripper.open()
    assert gripper.close_jaws().caught, gripper.last_reason


def test_misses_a_box_wider_than_the_opening():
    box = make_box(1, 0.100, 0.100, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z, 0.0))
    assert not gripper.close_jaws().caught
    assert gripper.last_reason == "object 1 is 0.100 m across the jaws, opening 0.085 m"


def test_misses_when_the_fingertips_would_go_below_the_table():
    box = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    sim.set_tcp(tcp_pose(0.40, 0.0, 0.010, np.pi / 2))
    assert not gripper.close_jaws().caught
    assert gripper.last_reason == "finger below the table"


def test_closing_on_nothing():
    gripper, sim = make_gripper(make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0))
    sim.set_tcp(tcp_pose(0.60, 0.2, GRASP_Z, 0.0))
    result = gripper.close_jaws()
    assert not result.caught and result.width_m == 0.0
    assert gripper.last_reason == "no object between the jaws"


def test_slippery_object_is_caught_then_slides_out_while_lifting():
    can = make_box(1, 0.120, 0.040, 0.040, 0.40, 0.0, slippery=True)
    gripper, sim = make_gripper(can)
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z, np.pi / 2))
    assert gripper.close_jaws().caught and sim.held_obj_id == 1
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z + 0.01, np.pi / 2))
    assert sim.held_obj_id == 1 and gripper.width_m() > 0.03  # still held 1 cm up
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z + 0.03, np.pi / 2))
    assert sim.held_obj_id is None and gripper.width_m() == 0.0
    assert "slippery" in gripper.last_reason and can.on_table
    bottom = can.vertices_base()[:, 2].min()
    assert abs(bottom - sim.world.table_height_at(0.40, 0.0)) < 1e-6  # back on the table


def _catch(gripper: SimGripper, sim: SimContext, x: float, y: float) -> None:
    sim.set_tcp(tcp_pose(x, y, GRASP_Z, np.pi / 2))
    assert gripper.close_jaws().caught, gripper.last_reason


def test_release_above_the_bin_places_the_object():
    box = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    _catch(gripper, sim, 0.40, 0.0)
    sim.set_tcp(tcp_pose(0.25, -0.42, 0.18, np.pi / 2))
    version = sim.world.version
    gripper.open()
    assert sim.objects_placed == 1 and sim.held_obj_id is None and sim.T_tcp_held is None
    assert not box.on_table and sim.world.objects_on_table() == []
    assert sim.world.version > version
    assert gripper.width_m() == SPEC.max_opening_m


def test_release_outside_the_bin_drops_the_object_back_on_the_table():
    box = make_box(1, 0.050, 0.025, 0.025, 0.40, 0.0)
    gripper, sim = make_gripper(box)
    _catch(gripper, sim, 0.40, 0.0)
    sim.set_tcp(tcp_pose(0.55, 0.10, 0.20, np.pi / 2))
    gripper.open()
    assert sim.objects_placed == 0 and sim.held_obj_id is None
    assert box.on_table and sim.world.objects_on_table() == [box]
    v = box.vertices_base()
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # resting on the table
    np.testing.assert_allclose(v[:, :2].mean(axis=0), [0.55, 0.10], atol=1e-9)


def test_jaw_travel_honours_the_timeout():
    slow = GripperSpec(model="slow", max_opening_m=0.085, close_time_s=0.5)
    gripper, sim = make_gripper(make_box(1, 0.05, 0.025, 0.025, 0.4, 0.0), speed_factor=1.0,
                                spec=slow)
    t0 = time.perf_counter()
    with pytest.raises(DeviceTimeout):
        gripper.close_jaws(timeout_s=0.02)
    assert time.perf_counter() - t0 < 0.3
    gripper, sim = make_gripper(speed_factor=25.0, spec=slow)
    t0 = time.perf_counter()
    gripper.close_jaws(timeout_s=1.0)  # on nothing: the full stroke
    elapsed = time.perf_counter() - t0
    assert 0.5 / 25.0 <= elapsed < 0.5  # sleeps close_time_s / speed_factor of wall time
    t_sim = sim.sim_time_s
    gripper.open(timeout_s=1.0)
    assert sim.sim_time_s - t_sim == pytest.approx(0.5)  # back over the whole stroke
    gripper.open(timeout_s=1.0)
    assert sim.sim_time_s - t_sim == pytest.approx(0.5)  # already open: answers at once


def test_preshape_moves_the_jaws_to_a_width_over_the_stroke_between():
    gripper, sim = make_gripper()
    assert gripper.can_preshape
    t0 = sim.sim_time_s
    gripper.preshape(0.0425)
    assert gripper.width_m() == 0.0425
    assert sim.sim_time_s - t0 == pytest.approx(0.5 * SPEC.close_time_s)  # half the stroke
    for bad in (0.0, -0.01, 0.0851, float("nan")):
        with pytest.raises(ValueError, match="pre-shape width"):
            gripper.preshape(bad)
    assert gripper.width_m() == 0.0425  # refused: nothing moved
    gripper.open()
    assert sim.sim_time_s - t0 == pytest.approx(SPEC.close_time_s)


def test_a_rim_pinch_is_refused_by_the_geometric_rules():
    """The geometric rules take the whole object's extent across the jaws (and its
    centroid) as a straddling grasp's: a bowl pinched at its rim, one pad in the hollow,
    is 'too wide for the opening' here. Physics mode catches it (tests/test_physics.py)."""
    from simulators.shapes import bowl

    shape = bowl()
    T = np.eye(4)
    T[:3, 3] = [0.40, 0.0, 0.0]
    gripper, sim = make_gripper(SimObject(1, "bowl", shape.seen, shape.mesh.vertices,
                                          shape.mesh.triangles, T))
    gripper.preshape(0.031)
    sim.set_tcp(tcp_pose(0.40 + 0.043 - 0.031 / 2, 0.0, 0.032, 0.0))
    assert not gripper.close_jaws().caught
    assert gripper.last_reason == "object 1 is 0.080 m across the jaws, opening 0.031 m"


def test_calls_before_connect_raise():
    world = World(table_normal=np.array([0.0, 0.0, 1.0]), table_point=np.zeros(3))
    gripper = SimGripper(SPEC, {}, SimContext(world))
    with pytest.raises(NotConnected):
        gripper.close_jaws()
    with pytest.raises(NotConnected):
        gripper.width_m()


def test_pads_stop_on_the_wider_object_and_pass_a_narrower_one_beside_it():
    """A 60 mm box on a 30 mm cube it hides, grasped across both: the pads stop on the
    box, the cube touches neither pad. Two boxes side by side, one at each pad, are both
    between the jaws: a miss."""
    cube = make_box(1, 0.03, 0.03, 0.03, 0.40, 0.0)
    top = make_box(2, 0.06, 0.06, 0.025, 0.40, 0.0)
    top.T_base_obj[2, 3] = 0.03  # resting on the cube
    gripper, sim = make_gripper(cube, top)
    sim.set_tcp(tcp_pose(0.40, 0.0, 0.034, 0.0))  # pads span z 0.015..0.053: both objects
    result = gripper.close_jaws()
    assert result.caught and sim.held_obj_id == 2, gripper.last_reason
    assert result.width_m == pytest.approx(0.06, abs=0.001)
    left = make_box(1, 0.025, 0.025, 0.025, 0.3855, 0.0)
    right = make_box(2, 0.025, 0.025, 0.025, 0.4145, 0.0)
    gripper, sim = make_gripper(left, right)
    sim.set_tcp(tcp_pose(0.40, 0.0, GRASP_Z, 0.0))
    assert not gripper.close_jaws().caught
    assert gripper.last_reason == "objects 1, 2 are all between the jaws"
