"""State shared by the twins of one simulated cell: world, simulated clock, speed factor,
current TCP pose and arm joints, the object the gripper holds and, with `sim.physics: mujoco`, the physics
engine (simulators.physics.MujocoPhysics) that moves everything."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from simulators.world import World

# A hold no one releases (its holder died) lets time go on after this much wall time.
HOLD_MAX_WALL_S = 10.0
END_REST_MAX_S = 5.0  # after a run, wait at most this long (simulated) for objects to rest


@dataclass
class SimHold:
    """SimContext.hold_at: `reached` is set when simulated time gets to t_s; time stays
    there until release()."""

    t_s: float
    reached: threading.Event = field(default_factory=threading.Event)
    released: threading.Event = field(default_factory=threading.Event)

    def release(self) -> None:
        self.released.set()


@dataclass
class SimContext:
    world: World
    speed_factor: float = 10.0  # simulated seconds per wall second; inf = no sleeping
    seed: int = 0
    sim_time_s: float = 0.0
    T_base_tcp: np.ndarray = field(default_factory=lambda: np.eye(4))
    held_obj_id: int | None = None
    T_tcp_held: np.ndarray | None = None  # pose of the held object in the TCP frame
    slip_above_z_m: float | None = None  # a slippery held object slides out above this TCP z
    on_slip: Callable[[], None] | None = None  # the gripper's release, called when it does
    place_region_min_m: np.ndarray | None = None  # released above this box = placed
    place_region_max_m: np.ndarray | None = None
    objects_placed: int = 0
    # The arm as the camera twin renders it: motion.robot.RobotModel and its joints now
    # (rad), set by the arm twin on connect and at every trajectory sample; None: no arm.
    arm_model: object | None = None
    arm_q_rad: np.ndarray | None = None
    # simulators.physics.MujocoPhysics, or None for the geometric twins: then the gripper
    # judges grasps from the meshes and a held object travels rigidly with the TCP.
    physics: object | None = None
    lock: threading.RLock = field(default_factory=threading.RLock)
    _hold: "SimHold | None" = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.physics is not None:
            self.physics.attach(self)

    def attach_physics(self, physics) -> None:
        with self.lock:
            self.physics = physics
            physics.attach(self)

    def advance(self, dt_s: float) -> None:
        """Simulated time passes; with physics, everything moves for dt_s (towards the TCP
        set last: the arm twin sets each sample's TCP before advancing over it). When this
        reaches a pending `hold_at` time, it returns only once that hold is released."""
        with self.lock:
            self.sim_time_s += dt_s
            if self.physics is not None:
                self.physics.ensure_world(self.world)
                self.physics.advance(dt_s)
            hold = self._hold
            if hold is not None and self.sim_time_s >= hold.t_s - 1e-9:
                self._hold = None
            else:
                hold = None
        if hold is not None:  # outside the lock: the holder captures meanwhile
            hold.reached.set()
            hold.released.wait(HOLD_MAX_WALL_S)

    def come_to_rest(self, max_s: float = END_REST_MAX_S) -> float:
        """After a run, before counting objects_placed: with physics, let what still moves
        come to rest (MujocoPhysics.come_to_rest); nothing moves on the geometric twins.
        Returns the simulated seconds waited."""
        return 0.0 if self.physics is None else self.physics.come_to_rest(self, max_s)

    def hold_at(self, t_s: float) -> "SimHold":
        """Stop simulated time at t_s (when an advance reaches it) until the hold is
        released: something happens at exactly that instant, whatever the wall clock
        (a capture while the arm moves, on twins that run faster than real time)."""
        hold = SimHold(float(t_s))
        with self.lock:
            if self._hold is not None:
                self._hold.release()
            self._hold = hold
        return hold

    def wait_until(self, t_s: float) -> None:
        """Let simulated time pass until t_s (nothing when it has already)."""
        with self.lock:
            dt = t_s - self.sim_time_s
        if dt > 0:
            self.advance(dt)

    def set_tcp(self, T_base_tcp: np.ndarray) -> None:
        """Move the TCP; a held object travels with it (with physics: the hand's target,
        reached by the next advance; the jaws carry what they hold)."""
        with self.lock:
            self.T_base_tcp = np.array(T_base_tcp, dtype=float)
            if self.physics is not None:
                self.physics.ensure_world(self.world)
                self.physics.set_tcp(self.T_base_tcp)
            if self.held_obj_id is not None and self.T_tcp_held is not None:
                obj = self.world.get(self.held_obj_id)
                obj.T_base_obj = self.T_base_tcp @ self.T_tcp_held
                self.world.touch()
                if self.slip_above_z_m is not None and self.T_base_tcp[2, 3] > self.slip_above_z_m:
                    self.on_slip()
