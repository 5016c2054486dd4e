"""MuJoCo physics mode (simulators/physics.py, sim.physics: mujoco): grasps, slips, pushes,
toppling stacks, determinism, and whole simulated runs that clear the scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.config import load_system
from cell.wiring import T_base_cam_of, build_devices, camera_spec_of, gripper_spec_of
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from simulators.gripper_twin import SimGripper
from simulators.physics import (MATERIALS, MujocoPhysics, convex_parts, is_convex,
                                mass_properties, mesh_key, SHIPPED_PARTS_DIR)
from simulators.scenarios import BIN_HALF_SIZE_M, make_world
from simulators.shapes import SHAPE_BUILDERS, make_shape
from simulators.world import SimObject, World

ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = {name: ROOT / "configs" / f"{name}.yaml" for name in ("system1", "system2")}
SAMPLE_S = 0.008  # the arm twin's trajectory sample interval
BIN_TCP = (0.25, -0.42, 0.18)  # the systems' place pose


@pytest.fixture(scope="module")
def cfg2():
    return load_system(SYSTEMS["system2"])


def rot_z(a: float) -> np.ndarray:
    return Rotation.from_euler("z", a).as_matrix()


def tcp_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """Top-down TCP: tool z down, jaws closing along (cos yaw, sin yaw, 0)."""
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def scene(items: list[tuple[str, float, float, float]], support: dict[int, tuple] | None = None,
          base: World | None = None) -> World:
    """Scenario 1's table, fixture and bin with objects (kind, x, y, yaw) standing on the
    tilted table; `support[i] = (j, dx, dy)` stands object i on object j's top instead,
    offset (dx, dy) in j's frame."""
    world = base or make_world(1, 0)
    R_tilt = Rotation.align_vectors([world.table_normal], [[0.0, 0.0, 1.0]])[0].as_matrix()
    objects = []
    for i, (kind, x, y, yaw) in enumerate(items):
        shape = make_shape(kind)
        T = np.eye(4)
        if support and i in support:
            j, dx, dy = support[i]
            below = objects[j]
            T_rel = np.eye(4)
            T_rel[:3, :3] = rot_z(yaw)
            T_rel[:3, 3] = [dx, dy, below.vertices_obj[:, 2].max()]
            T = below.T_base_obj @ T_rel
        else:
            T[:3, :3] = R_tilt @ rot_z(yaw)
            T[:3, 3] = [x, y, world.table_height_at(x, y)]
        objects.append(SimObject(i, kind, shape.seen, shape.mesh.vertices, shape.mesh.triangles,
                                 T, slippery=shape.slippery))
    world.objects = objects
    world.touch()
    return world


class Cell:
    """A physics SimContext with the gripper twin, driven like the arm twin drives it."""

    def __init__(self, world: World, cfg) -> None:
        place = cfg.system.place
        self.sim = SimContext(world, speed_factor=float("inf"),
                              place_region_min_m=np.asarray(place.bin_min, float),
                              place_region_max_m=np.asarray(place.bin_max, float))
        self.physics = MujocoPhysics(world, gripper_spec_of(cfg))
        self.sim.attach_physics(self.physics)
        self.gripper = SimGripper(gripper_spec_of(cfg), {}, self.sim)
        self.gripper.connect()
        self.T = tcp_pose(0.45, 0.0, 0.35, 0.0)
        self.sim.set_tcp(self.T)

    def move(self, T_goal: np.ndarray, speed_m_s: float = 0.25) -> None:
        """A straight TCP line in SAMPLE_S samples: set each sample's TCP, then advance."""
        p0, p1 = self.T[:3, 3], T_goal[:3, 3]
        n = max(1, int(np.ceil(np.linalg.norm(p1 - p0) / speed_m_s / SAMPLE_S)))
        for k in range(1, n + 1):
            T = T_goal.copy()
            T[:3, 3] = p0 + (p1 - p0) * k / n
            self.sim.set_tcp(T)
            self.sim.advance(SAMPLE_S)
        self.T = T_goal.copy()

    def pick_and_place(self, obj_id: int, yaw: float | None = None,
                       along_m: float = 0.0) -> list[str]:
        """Top-down grasp of an object (as perception.grasp_pose places the pads), lift,
        carry to the bin, release; the gripper's reason after each step. `along_m` moves
        the grasp that far from the object's centre across the closing direction."""
        obj = self.sim.world.get(obj_id)
        v = obj.vertices_base()
        c, top = 0.5 * (v.min(0) + v.max(0)), v[:, 2].max()
        if yaw is None:  # close across the narrower side
            ext = np.ptp(obj.vertices_obj, axis=0)
            axis = obj.T_base_obj[:3, 0] if ext[0] <= ext[1] else obj.T_base_obj[:3, 1]
            yaw = float(np.arctan2(axis[1], axis[0]))
        c = c + along_m * np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        spec = self.gripper.spec
        table = self.sim.world.table_height_at(c[0], c[1])
        z = max(top - spec.finger_depth_m / 2 - 0.003, table + spec.finger_depth_m / 2 + 0.003)
        reasons = []
        self.gripper.open()
        self.move(tcp_pose(c[0], c[1], top + 0.10, yaw), 0.5)
        self.move(tcp_pose(c[0], c[1], z, yaw))
        self.caught = self.gripper.close_jaws()
        reasons.append(self.gripper.last_reason)
        if not self.caught.caught:
            self.gripper.open()
            self.move(tcp_pose(c[0], c[1], top + 0.10, yaw))
            return reasons
        self.move(tcp_pose(c[0], c[1], z + 0.15, yaw))
        self.width_after_lift = self.gripper.width_m()
        reasons.append(self.gripper.last_reason)
        self.move(tcp_pose(*BIN_TCP, yaw), 0.5)
        self.gripper.open()
        reasons.append(self.gripper.last_reason)
        self.move(tcp_pose(0.45, 0.0, 0.35, yaw), 0.5)
        return reasons


# ---------------------------------------------------------------- building blocks
def test_mass_properties_of_a_block_match_the_closed_form():
    sx, sy, sz = 0.05, 0.025, 0.025
    mesh = make_shape("block_50x25x25").mesh
    mass, com, inertia = mass_properties(mesh.vertices, mesh.triangles, 1000.0)
    m = 1000.0 * sx * sy * sz
    assert mass == pytest.approx(m, rel=1e-9)
    np.testing.assert_allclose(com, [0, 0, sz / 2], atol=1e-12)
    np.testing.assert_allclose(np.diag(inertia), [m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12,
                                                  m * (sx**2 + sy**2) / 12], rtol=1e-9)


def test_non_convex_shapes_are_decomposed_from_the_shipped_library():
    non_convex = []
    for kind in SHAPE_BUILDERS:
        mesh = make_shape(kind).mesh
        if is_convex(mesh.vertices, mesh.triangles):
            assert len(convex_parts(mesh.vertices, mesh.triangles)) == 1
            continue
        non_convex.append(kind)
        assert (SHIPPED_PARTS_DIR / f"{mesh_key(mesh.vertices, mesh.triangles)}.npz").exists(), kind
        parts = convex_parts(mesh.vertices, mesh.triangles)
        assert len(parts) >= 2
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        for p in parts:  # every part lies within the object
            assert np.all(p.min(0) >= lo - 1e-3) and np.all(p.max(0) <= hi + 1e-3)
    assert {"mug", "bowl", "ring", "arch"} <= set(non_convex)
    assert "long_can" in MATERIALS


# ---------------------------------------------------------------- grasps
def test_a_block_is_caught_lifted_and_placed_in_the_bin(cfg2):
    """Closing ends once the pads press on the block with the full force and stand still
    (the gripper's "stopped"): the jaws travel 60 of the 2F-85's 85 mm, so well inside
    close_time_s, and the grip holds through lift and carry."""
    world = scene([("block_50x25x25", 0.45, 0.0, 0.3), ("block_25x25x25", 0.52, 0.10, 0.0)])
    cell = Cell(world, cfg2)
    close, timed = cell.gripper.close_jaws, []

    def timed_close(*args, **kwargs):
        t0 = cell.sim.sim_time_s
        result = close(*args, **kwargs)
        timed.append(cell.sim.sim_time_s - t0)
        return result

    cell.gripper.close_jaws = timed_close
    caught, lifted, placed = cell.pick_and_place(0)
    stroke = (cell.gripper.spec.max_opening_m - cell.caught.width_m) / cell.gripper.spec.max_opening_m
    assert stroke * cell.gripper.spec.close_time_s < timed[0] < 0.9 * cell.gripper.spec.close_time_s
    assert cell.caught.caught and 0.023 < cell.caught.width_m < 0.0255
    assert caught.startswith("caught object 0, 0.02")
    assert cell.width_after_lift > 0.02 and lifted == caught  # still held after the lift
    assert placed == "placed object 0 in the bin"
    assert cell.sim.objects_placed == 1 and cell.sim.held_obj_id is None
    block = world.get(0)
    assert not block.on_table
    assert np.all(np.abs(block.T_base_obj[:2, 3] - BIN_TCP[:2]) < 0.09)  # inside the bin walls
    assert world.get(1).on_table
    np.testing.assert_allclose(world.get(1).T_base_obj[:3, 3], [0.52, 0.10, world.table_height_at(0.52, 0.10)],
                               atol=1e-4)  # the neighbour stayed put
    stats = cell.physics.counters()
    assert stats["attempts"] == 1 and stats["steps"] > 0 and stats["attempt_wall_ms_mean"] > 0


def test_a_bowl_too_wide_for_the_open_jaws_is_pinched_at_its_rim_and_placed(cfg2):
    """The 80 mm bowl leaves the 2F-85's 85 mm opening no room (scenarios 3 and 5). Pre-
    shaped as the planner's rim grasps are (a 25 mm slab plus two clearances), one pad
    comes down in the hollow and one outside, their pads half a pad deep on the wall; the
    jaws close on the wall, lift the bowl and carry it to the bin."""
    world = scene([("bowl", 0.45, 0.0, 0.0)])
    cell = Cell(world, cfg2)
    spec, c_m = cell.gripper.spec, cfg2.gripper.collision_clearance_m
    bowl = world.get(0)
    v = bowl.vertices_base()
    centre, top, rim_r = 0.5 * (v.min(0) + v.max(0)), v[:, 2].max(), 0.5 * np.ptp(v[:, 0])
    width = 0.025 + 2 * c_m
    # the outer pad's inner face a clearance outside the rim, the pads' middle a
    # clearance below the rim's top (the tips half a pad deep)
    x, z = centre[0] + rim_r + c_m - width / 2, top - c_m
    cell.gripper.preshape(width)
    assert cell.gripper.width_m() == pytest.approx(width, abs=0.001)
    cell.move(tcp_pose(x, centre[1], top + 0.10, 0.0), 0.5)
    cell.move(tcp_pose(x, centre[1], z, 0.0))
    assert cell.gripper.width_m() == pytest.approx(width, abs=0.001)  # nothing hit on the way
    caught = cell.gripper.close_jaws()
    assert caught.caught and caught.width_m < 0.02, cell.gripper.last_reason  # the wall
    cell.move(tcp_pose(x, centre[1], z + 0.15, 0.0))
    assert cell.gripper.width_m() > spec.min_width_m  # still held after the lift
    cell.move(tcp_pose(*BIN_TCP, 0.0), 0.5)
    cell.gripper.open()
    assert cell.gripper.last_reason == "placed object 0 in the bin"
    assert cell.sim.objects_placed == 1 and not bowl.on_table


def kick(cell: Cell, v_m_s: list[float], dt_s: float = 0.02) -> None:
    """Give the first object velocity v_m_s with a force over dt_s (a user force wakes a
    sleeping body in MuJoCo; writing qvel would not)."""
    b = cell.physics._bodies[0]
    mass = float(cell.physics.model.body_mass[b.body_id])
    force = mass * (np.asarray(v_m_s, float) / dt_s + [0.0, 0.0, 9.81])
    cell.physics.data.xfrc_applied[b.body_id, :3] = force
    cell.sim.advance(dt_s)
    cell.physics.data.xfrc_applied[b.body_id, :3] = 0.0


def test_an_object_still_rolling_in_the_bin_counts_once_it_rests(cfg2):
    world = scene([("ball", 0.45, 0.0, 0.0)])
    ball = world.objects[0]  # moved onto the bin's floor (5 mm), off its middle
    x, y = BIN_TCP[0] - 0.06, BIN_TCP[1] + 0.06
    ball.T_base_obj[:3, 3] = [x, y, world.table_height_at(x, y) + 0.006]
    cell = Cell(world, cfg2)  # settled: at rest on the floor
    kick(cell, [0.4, -0.3, 0.0])  # the cell has finished
    assert cell.sim.objects_placed == 0  # rolling: not yet at rest in the bin
    waited = cell.sim.come_to_rest()
    assert 0.1 < waited < 5.0 and cell.sim.objects_placed == 1
    assert cell.physics.all_at_rest() and not ball.on_table


def test_an_object_that_bounces_out_of_the_bin_is_on_the_table_again(cfg2):
    world = scene([("ball", 0.45, 0.0, 0.0)])
    ball = world.objects[0]  # let go into the bin: it bounces up and over the +x wall
    x, y = BIN_TCP[0], BIN_TCP[1]
    ball.T_base_obj[:3, 3] = [x, y, world.table_height_at(x, y) + 0.006]
    cell = Cell(world, cfg2)
    kick(cell, [0.9, 0.0, 1.4])
    seen = []  # (over the bin, on the table, world version) every 50 ms
    for _ in range(40):
        cell.sim.advance(0.05)
        seen.append((abs(ball.T_base_obj[0, 3] - x) < 0.1, ball.on_table, world.version))
    centre = ball.T_base_obj[:3, 3]
    assert centre[0] > x + BIN_HALF_SIZE_M and centre[2] > world.table_height_at(*centre[:2]) - 0.01
    assert any(over and not on for over, on, _ in seen)  # in the air over the bin: not on the table
    assert ball.on_table and cell.sim.objects_placed == 0  # out on the table: the camera renders it
    assert seen[-1][2] > seen[0][2]


def test_closing_over_nothing_says_so(cfg2):
    cell = Cell(scene([("block_25x25x25", 0.45, 0.0, 0.0)]), cfg2)
    cell.gripper.open()
    cell.move(tcp_pose(0.55, 0.12, 0.03, 0.0))
    result = cell.gripper.close_jaws()
    assert not result.caught and result.width_m == 0.0
    assert cell.gripper.last_reason == "closed on nothing"
    assert cell.gripper.width_m() < cell.gripper.spec.min_width_m


def test_the_long_can_slips_out_of_the_jaws_when_grasped_off_its_centre(cfg2):
    base = make_world(4, 0)
    can = base.get(0)
    assert can.kind == "long_can"
    base.objects = [can]
    cell = Cell(base, cfg2)
    # Across the can (its axis is object x): the jaws close along object y, 85 mm from
    # the middle of the 200 mm can.
    axis = can.T_base_obj[:3, 1]
    reasons = cell.pick_and_place(0, yaw=float(np.arctan2(axis[1], axis[0])), along_m=0.085)
    assert cell.caught.caught and 0.048 < cell.caught.width_m < 0.051
    # It swings about the jaws as it is lifted and slides out on the way to the bin.
    assert "object 0 slipped out of the jaws while" in " ".join(reasons[1:])
    assert cell.sim.held_obj_id is None and cell.sim.objects_placed == 0
    bottom = ((can.vertices_base() - base.table_point) @ base.table_normal).min()
    assert can.on_table and abs(bottom) < 0.003  # back on the table


def test_the_long_can_grasped_near_its_middle_is_carried_to_the_bin(cfg2):
    base = make_world(4, 0)
    base.objects = [base.get(0)]
    cell = Cell(base, cfg2)
    axis = base.get(0).T_base_obj[:3, 1]
    cell.pick_and_place(0, yaw=float(np.arctan2(axis[1], axis[0])), along_m=0.02)
    assert cell.caught.caught and cell.sim.objects_placed == 1


def test_a_pushed_neighbour_stays_where_physics_left_it_and_the_camera_shows_it(cfg2):
    world = scene([("block_25x25x25", 0.45, 0.0, 0.0), ("block_25x25x25", 0.45, 0.075, 0.0)])
    cell = Cell(world, cfg2)
    camera = SimCamera(camera_spec_of(cfg2), T_base_cam_of(cfg2), {}, cell.sim)
    camera.connect()
    before = world.get(1).T_base_obj.copy()
    pixels_before = _object_points(camera, 1)
    # Open jaws down beside the target, jaws along y: the right pad (outer face 50.5 mm
    # from the TCP) is 12 mm short of the neighbour; then 30 mm sideways into it.
    cell.gripper.open()
    cell.move(tcp_pose(0.45, 0.0, 0.10, np.pi / 2))
    cell.move(tcp_pose(0.45, 0.0, 0.02, np.pi / 2))
    cell.move(tcp_pose(0.45, 0.03, 0.02, np.pi / 2), 0.05)
    cell.move(tcp_pose(0.45, 0.03, 0.20, np.pi / 2))
    cell.sim.advance(0.5)  # let it come to rest
    after = world.get(1).T_base_obj
    shift = after[:3, 3] - before[:3, 3]
    assert 0.01 < shift[1] < 0.025 and abs(shift[0]) < 0.005  # pushed along +y, ~18 mm
    np.testing.assert_allclose(after, cell.physics.object_pose(1), atol=1e-4)  # written back
    assert world.get(1).on_table
    pixels_after = _object_points(camera, 1)
    moved = pixels_after.mean(0) - pixels_before.mean(0)
    assert moved[1] == pytest.approx(shift[1], abs=0.003)  # the next capture shows it there
    np.testing.assert_allclose(world.get(0).T_base_obj, scene([("block_25x25x25", 0.45, 0.0, 0.0)]).get(0).T_base_obj,
                               atol=1e-4)


def _object_points(camera: SimCamera, obj_id: int) -> np.ndarray:
    """Base-frame points of the pixels on one object in a capture."""
    frame, labels = camera.capture_with_labels()
    K = frame.intrinsics
    v, u = np.nonzero((labels == obj_id) & (frame.depth_m > 0))
    z = frame.depth_m[v, u]
    p_cam = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    return p_cam @ frame.T_base_cam[:3, :3].T + frame.T_base_cam[:3, 3]


def test_a_stack_that_would_topple_topples_when_settled(cfg2):
    # A 75 mm block on a 25 mm cube, its centre 30 mm out: beyond the support edge.
    world = scene([("block_25x25x25", 0.45, 0.0, 0.0), ("block_75x25x25", 0, 0, 0.0),
                   ("block_50x25x25", 0.52, 0.10, 0.0), ("block_75x25x25", 0, 0, 0.0)],
                  support={1: (0, 0.030, 0.0), 3: (2, 0.005, 0.0)})
    z_top = world.get(1).T_base_obj[2, 3]
    MujocoPhysics(world, gripper_spec_of(cfg2))
    fallen = world.get(1)
    assert fallen.T_base_obj[2, 3] < z_top - 0.005  # it came down
    assert fallen.T_base_obj[:3, 2] @ world.table_normal < np.cos(np.radians(15))  # tipped
    assert fallen.on_table
    stable = world.get(3)  # centred on its support: stays
    assert stable.T_base_obj[:3, 2] @ world.table_normal > np.cos(np.radians(0.5))


def test_settling_leaves_generated_scenes_as_they_are(cfg2):
    for scenario, seed in ((2, 0), (5, 1), (6, 0)):
        world = make_world(scenario, seed)
        before = [o.T_base_obj.copy() for o in world.objects]
        MujocoPhysics(world, gripper_spec_of(cfg2))
        for T0, o in zip(before, world.objects):
            assert np.abs(o.T_base_obj[:3, 3] - T0[:3, 3]).max() < 0.002, (scenario, seed, o.kind)


def test_a_new_world_rebuilds_the_physics(cfg2):
    cell = Cell(scene([("block_25x25x25", 0.45, 0.0, 0.0)]), cfg2)
    fresh = scene([("block_50x25x25", 0.50, 0.05, 0.0), ("cylinder", 0.40, -0.05, 0.0)],
                  base=make_world(3, 1))
    cell.sim.world = fresh  # a soak's refill
    cell.move(tcp_pose(0.45, 0.0, 0.30, 0.0))
    assert cell.physics.world is fresh and len(cell.physics._bodies) == 2
    caught, _, placed = cell.pick_and_place(1)
    assert caught.startswith("caught object 1") and placed == "placed object 1 in the bin"


def test_physics_is_deterministic(cfg2):
    def run() -> tuple:
        world = scene([("block_50x25x25", 0.45, 0.0, 0.3), ("block_25x25x25", 0.45, 0.045, 0.0),
                       ("cylinder", 0.52, -0.08, 0.0)])
        cell = Cell(world, cfg2)
        reasons = cell.pick_and_place(0) + cell.pick_and_place(2)
        poses = b"".join(o.T_base_obj.tobytes() for o in world.objects)
        return reasons, poses, cell.physics.steps, cell.sim.objects_placed, cell.physics.data.qpos.tobytes()

    assert run() == run()


# ---------------------------------------------------------------- whole runs
@pytest.mark.integration
@pytest.mark.parametrize("system", sorted(SYSTEMS))
def test_a_simulated_run_with_physics_clears_scenario_1(system, tmp_path):
    from cell.runner import RunOptions, run_cell

    cfg = load_system(SYSTEMS[system])
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=float("inf"),
                            physics="mujoco")
    assert devices.sim.physics is not None
    report = run_cell(cfg, devices, RunOptions(True, 1, 0, 20, float("inf")), tmp_path)
    assert report["end_state"] == "done"
    assert report["objects_picked"] == report["objects_total"] == devices.sim.objects_placed
    assert not any(o.on_table for o in devices.sim.world.objects)
    assert report["physics"]["attempts"] == report["attempts"]
    assert report["physics"]["steps"] > 0
    lines = [json.loads(l) for l in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    assert [l["outcome"] for l in lines].count("placed") == report["objects_total"]


@pytest.mark.integration
def test_a_simulated_run_with_physics_is_deterministic(tmp_path):
    from cell.runner import RunOptions, run_cell

    cfg = load_system(SYSTEMS["system2"])

    def run(out: Path) -> tuple:
        devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=float("inf"),
                                physics="mujoco")
        report = run_cell(cfg, devices, RunOptions(True, 1, 0, 3, float("inf")), out)
        cycles = [{k: v for k, v in json.loads(line).items()  # all but wall-clock timings
                   if not (k.endswith("_ms") or k == "wall_s")}
                  for line in (out / "cycles.jsonl").read_text().splitlines()]
        counters = {k: v for k, v in report["physics"].items() if "wall" not in k}
        poses = b"".join(o.T_base_obj.tobytes() for o in devices.sim.world.objects)
        return cycles, counters, poses, report["sim_s"], devices.sim.objects_placed

    first, second = run(tmp_path / "a"), run(tmp_path / "b")
    assert first[1]["attempts"] >= 2
    assert first == second
