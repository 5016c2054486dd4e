"""Protocol-level emulator of an Elite Robots EC controller, driven by the arm twin.

Serves JSON-RPC 2.0 on the command port (8055 by default) and the binary monitor stream
on the monitor port (8056), in the wire format of hal.arms.elite_protocol, on loopback.
Moves are played on a SimArm in a background thread: `moveByJoint` plans
`plan_joint_move` from the twin's joints with the model's limits scaled by speed%
(velocity ×s, acceleration ×s², jerk ×s³, so the move takes exactly 1/s of the full-speed
duration); `moveByLine` plans `plan_linear_move` to the forward kinematics of the joint
target at `speed` mm/s. The monitor's TimeStamp is the twin's simulated clock (ms).

Controller model: robotState is ESTOP while an e-stop is latched, COLLISION / ERROR
while a collision / alarm is latched, PLAY while a move runs, else STOP. A fault turns the
servo off; `clearAlarm` clears the latches (not while the e-stop button is pressed) and
the servo must be switched on again (`set_servo_status`). State refusals answer JSON-RPC
error -32000, bad params -32602, an unknown method -32601.

Fault knobs: raise_alarm(code), press_estop() / release_estop(), collision(),
drop_connections(after_s=None), reply_delay_s, send_garbage(n).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from hal.arms.elite_protocol import (
    COMMAND_PORT, INVALID_PARAMS, LINEAR_SPEED_RANGE_MM_S, METHOD_NOT_FOUND, MONITOR_PERIOD_S,
    MONITOR_PORT, PARSE_ERROR, SERVER_ERROR, LineBuffer, MonitorPacket, Request, RobotMode,
    RobotState, as_floats, build_error, build_result, joints_from_wire,
    joints_to_wire, pack_monitor, parse_request, pose_from_wire, pose_to_wire,
)
from hal.errors import DeviceFault, ProtocolError
from hal.net import close_socket
from motion.errors import MotionError
from motion.ik import solve_ik
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointTrajectory
from simulators.arm_twin import SimArm

GARBAGE_REPLY = b"\x00\xff\xfe{{not json\n"
GARBAGE_PACKET = b"\xff\xff\xff\xff" + bytes(range(32))  # MessageSize 0xFFFFFFFF: lost sync


class _RpcFault(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


class EliteEmulator:
    def __init__(self, arm: SimArm, host: str = "127.0.0.1", port: int = COMMAND_PORT,
                 monitor_port: int = MONITOR_PORT, period_s: float = MONITOR_PERIOD_S) -> None:
        self.arm = arm
        self.model = arm.model
        self.host = host
        self.port = port  # the bound ports once started (port 0 = ephemeral)
        self.monitor_port = monitor_port
        self.period_s = period_s
        self.mode = RobotMode.REMOTE  # the pendant key switch
        self.reply_delay_s = 0.0
        self._lock = threading.RLock()
        self._servo_on = False
        self._synced = False
        self._alarms: list[int] = []  # active alarm numbers, newest first (getAlarmNum)
        self._alarm_active = False
        self._estop_pressed = False
        self._estop_latched = False
        self._collision = False
        self._outputs = 0
        self._inputs = 0
        self._move: threading.Thread | None = None
        self._drop_after_s: float | None = None
        self._garbage_replies = 0
        self._garbage_packets = 0
        self._received: list[Request] = []
        self._clients: set[socket.socket] = set()
        self._monitor_clients: set[socket.socket] = set()
        self._listeners: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()
        self._methods: dict[str, Callable[[dict], Any]] = {
            "getRobotMode": lambda p: int(self.mode),
            "getRobotState": lambda p: int(self.robot_state()),
            "getServoStatus": lambda p: self._servo_on,
            "set_servo_status": self._set_servo_status,
            "getMotorStatus": lambda p: self._synced,
            "syncMotorStatus": self._sync_motor_status,
            "clearAlarm": self._clear_alarm,
            "getAlarmNum": lambda p: list(self._alarms),
            "get_joint_pos": lambda p: joints_to_wire(self.arm.get_joint_positions()),
            "get_tcp_pose": lambda p: pose_to_wire(self.arm.get_tcp_pose()),
            "moveByJoint": self._move_by_joint,
            "moveByLine": self._move_by_line,
            "stop": self._stop_motion,
            "inverseKinematic": self._inverse_kinematic,
            "setOutput": self._set_output,
            "getOutput": lambda p: (self._outputs >> self._addr(p)) & 1,
            "getInput": lambda p: (self._inputs >> self._addr(p)) & 1,
        }

    # ------------------------------------------------------------ lifecycle
    def start(self) -> EliteEmulator:
        if not self.arm.is_connected:
            self.arm.connect()
        self._running.set()
        cmd = self._listen(self.port)
        mon = self._listen(self.monitor_port)
        self.port, self.monitor_port = cmd.getsockname()[1], mon.getsockname()[1]
        self._spawn(self._accept_loop, cmd, self._serve_client)
        self._spawn(self._accept_loop, mon, self._add_monitor_client)
        self._spawn(self._broadcast_loop)
        return self

    def stop(self) -> None:
        self._running.clear()
        self.arm.stop()
        for s in self._listeners:
            close_socket(s)
        self.drop_connections()
        for th in self._threads:
            th.join(timeout=2.0)
        if self._move is not None:
            self._move.join(timeout=2.0)
        self._listeners, self._threads = [], []

    def __enter__(self) -> EliteEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ fault knobs
    def raise_alarm(self, code: int, message: str = "servo alarm") -> None:
        """The controller alarms now: a running move halts, robotState ERROR, servo off."""
        with self._lock:
            self._alarms.insert(0, int(code))
            self._alarm_active = True
            self._servo_on = False
        self.arm.inject_fault(int(code), message)

    def press_estop(self) -> None:
        with self._lock:
            self._estop_pressed = self._estop_latched = True
            self._servo_on = False
        self.arm.emergency_stop()

    def release_estop(self) -> None:
        """The button is released; the state stays ESTOP until clearAlarm."""
        with self._lock:
            self._estop_pressed = False

    def collision(self) -> None:
        with self._lock:
            self._collision = True
            self._servo_on = False
        self.arm.inject_fault(int(RobotState.COLLISION), "collision detected")

    def drop_connections(self, after_s: float | None = None) -> None:
        """Close every client socket now, or `after_s` seconds into the next move."""
        if after_s is not None:
            with self._lock:
                self._drop_after_s = after_s
            return
        with self._lock:
            clients = list(self._clients | self._monitor_clients)
            self._clients.clear()
            self._monitor_clients.clear()
        for s in clients:
            close_socket(s)

    def send_garbage(self, n: int = 1, replies: bool = True, packets: bool = True) -> None:
        """The next n replies and/or the next n monitor packets are garbage bytes."""
        with self._lock:
            self._garbage_replies += n if replies else 0
            self._garbage_packets += n if packets else 0

    def output(self, addr: int) -> bool:
        """Digital output Y<addr> as set over setOutput."""
        with self._lock:
            return bool((self._outputs >> addr) & 1)

    def set_input(self, addr: int, on: bool) -> None:
        with self._lock:
            self._inputs = _set_bit(self._inputs, addr, on)

    @property
    def received(self) -> list[Request]:
        """Every request received, oldest first."""
        with self._lock:
            return list(self._received)

    def methods_received(self) -> list[str]:
        return [r.method for r in self.received]

    def robot_state(self) -> RobotState:
        with self._lock:
            if self._estop_latched:
                return RobotState.ESTOP
            if self._collision:
                return RobotState.COLLISION
            if self._alarm_active:
                return RobotState.ERROR
            if self._move is not None and self._move.is_alive():
                return RobotState.PLAY
            return RobotState.STOP

    # ------------------------------------------------------------ sockets
    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen()
        s.settimeout(0.1)  # lets the accept loop notice stop()
        self._listeners.append(s)
        return s

    def _spawn(self, target, *args) -> None:
        th = threading.Thread(target=target, args=args, daemon=True,
                              name=f"elite-emulator-{target.__name__}")
        th.start()
        self._threads.append(th)

    def _accept_loop(self, listener: socket.socket, on_client) -> None:
        while self._running.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # listener closed by stop()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            on_client(conn)

    def _add_monitor_client(self, conn: socket.socket) -> None:
        conn.settimeout(1.0)  # a client that stops reading is dropped, not waited for
        with self._lock:
            self._monitor_clients.add(conn)

    def _serve_client(self, conn: socket.socket) -> None:
        with self._lock:
            self._clients.add(conn)
        th = threading.Thread(target=self._client_loop, args=(conn,), daemon=True,
                              name="elite-emulator-client")
        th.start()

    def _client_loop(self, conn: socket.socket) -> None:
        lines = LineBuffer()
        try:
            while self._running.is_set():
                data = conn.recv(4096)
                if not data:
                    return
                try:
                    requests = lines.feed(data)
                except ProtocolError as exc:
                    conn.sendall(build_error(None, PARSE_ERROR, str(exc)))
                    continue
                for line in requests:
                    conn.sendall(self._answer(line))
        except OSError:
            return  # the client went away or drop_connections() closed it
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()

    def _answer(self, line: bytes) -> bytes:
        try:
            req = parse_request(line)
        except ProtocolError as exc:
            return build_error(None, PARSE_ERROR, str(exc))
        with self._lock:
            self._received.append(req)
        try:
            handler = self._methods.get(req.method)
            if handler is None:
                raise _RpcFault(METHOD_NOT_FOUND, f"Method not found: {req.method}")
            reply = build_result(req.id, handler(req.params))
        except _RpcFault as exc:
            reply = build_error(req.id, exc.code, str(exc))
        if self.reply_delay_s > 0:
            time.sleep(self.reply_delay_s)
        with self._lock:
            if self._garbage_replies > 0:
                self._garbage_replies -= 1
                return GARBAGE_REPLY
        return reply

    def _broadcast_loop(self) -> None:
        next_t = time.monotonic()
        while self._running.is_set():
            packet = pack_monitor(self._snapshot())
            with self._lock:
                if self._garbage_packets > 0:
                    self._garbage_packets -= 1
                    packet = GARBAGE_PACKET
                clients = list(self._monitor_clients)
            for conn in clients:
                try:
                    conn.sendall(packet)
                except OSError:
                    with self._lock:
                        self._monitor_clients.discard(conn)
                    close_socket(conn)
            next_t += self.period_s
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _snapshot(self) -> MonitorPacket:
        q = self.arm.get_joint_positions()
        status = self.arm.get_status()
        with self._lock:
            return MonitorPacket(
                stamp_ms=int(self.arm.sim.sim_time_s * 1000.0), q_rad=q,
                T_base_tcp=self.model.fk(q), qd_rad_s=status.joint_velocity_rad_s,
                state=self.robot_state(), mode=self.mode, servo_ready=self._servo_on,
                collision=self._collision, estop=self._estop_pressed or self._estop_latched,
                digital_inputs=self._inputs, digital_outputs=self._outputs)

    # ------------------------------------------------------------ methods
    def _set_servo_status(self, p: dict) -> bool:
        on = _param(p, "status", int) == 1
        with self._lock:
            if on and self.robot_state() != RobotState.STOP:
                raise _RpcFault(SERVER_ERROR, f"cannot switch the servo on in state "
                                              f"{self.robot_state().name}; clear the alarm first")
            if on and not self._synced:
                raise _RpcFault(SERVER_ERROR, "motor status not synchronised (syncMotorStatus)")
            self._servo_on = on
        return True

    def _sync_motor_status(self, p: dict) -> bool:
        with self._lock:
            self._synced = True
        return True

    def _clear_alarm(self, p: dict) -> bool:
        with self._lock:
            if self._estop_pressed:
                return True  # accepted, but the e-stop stays latched while pressed
            self._estop_latched = self._collision = self._alarm_active = False
            self._alarms.clear()
        self.arm.clear_fault()
        return True

    def _require_motion_allowed(self) -> None:
        if self.mode != RobotMode.REMOTE:
            raise _RpcFault(SERVER_ERROR, f"robot is in {self.mode.name} mode, not REMOTE")
        if self.robot_state() != RobotState.STOP:
            raise _RpcFault(SERVER_ERROR, f"robot state is {self.robot_state().name}")
        if not self._servo_on:
            raise _RpcFault(SERVER_ERROR, "servo is off")

    def _joint_target(self, p: dict, key: str = "targetPos") -> np.ndarray:
        try:
            q = joints_from_wire(_param(p, key, list), key)
        except ProtocolError as exc:
            raise _RpcFault(INVALID_PARAMS, str(exc)) from exc
        if not self.model.within_limits(q, tol=1e-6):
            raise _RpcFault(SERVER_ERROR, f"{key} outside the joint limits")
        return q

    def _move_by_joint(self, p: dict) -> bool:
        with self._lock:
            self._require_motion_allowed()
            q_goal = self._joint_target(p)
            pct = _param(p, "speed", (int, float))
            if not 0 < pct <= 100:
                raise _RpcFault(INVALID_PARAMS, f"speed {pct} % outside (0, 100]")
            s = pct / 100.0
            lim = self.model.limits
            limits = replace(lim, velocity_rad_s=lim.velocity_rad_s * s,
                             acceleration_rad_s2=lim.acceleration_rad_s2 * s**2,
                             jerk_rad_s3=lim.jerk_rad_s3 * s**3)
            traj = self._plan(lambda: plan_joint_move(self.arm.get_joint_positions(), q_goal,
                                                      limits, label="moveByJoint"))
            self._start_move(traj)
        return True

    def _move_by_line(self, p: dict) -> bool:
        with self._lock:
            self._require_motion_allowed()
            q_goal = self._joint_target(p)
            speed = _param(p, "speed", (int, float))
            lo, hi = LINEAR_SPEED_RANGE_MM_S
            if not lo <= speed <= hi or p.get("speed_type", 0) != 0:
                raise _RpcFault(INVALID_PARAMS, f"speed {speed} mm/s outside [{lo}, {hi}] or "
                                                "speed_type not 0 (linear speed)")
            traj = self._plan(lambda: plan_linear_move(
                self.model, self.arm.get_joint_positions(), self.model.fk(q_goal),
                self.model.limits, speed / 1000.0, label="moveByLine"))
            self._start_move(traj)
        return True

    def _plan(self, planner: Callable[[], JointTrajectory]) -> JointTrajectory:
        try:
            traj = planner()
        except MotionError as exc:
            raise _RpcFault(SERVER_ERROR, f"motion planning failed: {exc}") from exc
        problem = self.arm.safety.check_trajectory(traj)
        if problem is not None:
            raise _RpcFault(SERVER_ERROR, f"move refused: {problem}")
        return traj

    def _start_move(self, traj: JointTrajectory) -> None:
        if self._drop_after_s is not None:
            timer = threading.Timer(self._drop_after_s, self.drop_connections)
            timer.daemon = True
            timer.start()
            self._drop_after_s = None
        self._move = threading.Thread(target=self._play, args=(traj,), daemon=True,
                                      name="elite-emulator-move")
        self._move.start()

    def _play(self, traj: JointTrajectory) -> None:
        try:
            self.arm.execute(traj, timeout_s=math.inf)
        except DeviceFault:
            pass  # halted by a fault knob, which already latched the controller state

    def _stop_motion(self, p: dict) -> bool:
        self.arm.stop()
        return True

    def _inverse_kinematic(self, p: dict) -> list[float]:
        pose = _param(p, "targetPose", list)
        if p.get("unit_type", 1) == 0:  # rx, ry, rz in degrees
            try:
                pose = [*pose[:3], *np.radians(as_floats(pose, 6, "targetPose")[3:6])]
            except ProtocolError as exc:
                raise _RpcFault(INVALID_PARAMS, str(exc)) from exc
        try:
            T = pose_from_wire(pose, "targetPose")
        except ProtocolError as exc:
            raise _RpcFault(INVALID_PARAMS, str(exc)) from exc
        seed = (self._joint_target(p, "referencePos") if "referencePos" in p
                else self.arm.get_joint_positions())
        try:
            return joints_to_wire(solve_ik(self.model, T, seed))
        except MotionError as exc:
            raise _RpcFault(SERVER_ERROR, f"inverse kinematics failed: {exc}") from exc

    def _set_output(self, p: dict) -> bool:
        addr, status = self._addr(p), _param(p, "status", int)
        with self._lock:
            self._outputs = _set_bit(self._outputs, addr, status == 1)
        return True

    @staticmethod
    def _addr(p: dict) -> int:
        addr = _param(p, "addr", int)
        if not 0 <= addr < 64:
            raise _RpcFault(INVALID_PARAMS, f"addr {addr} outside 0..63")
        return addr


def _param(p: dict, key: str, types) -> Any:
    v = p.get(key)
    if v is None or isinstance(v, bool) or not isinstance(v, types):
        raise _RpcFault(INVALID_PARAMS, f"missing or mistyped parameter {key!r}: {v!r}")
    return v


def _set_bit(mask: int, bit: int, on: bool) -> int:
    return mask | (1 << bit) if on else mask & ~(1 << bit)

