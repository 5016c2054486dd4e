"""Dobot CR controller emulator (TCP/IP protocol V4) on loopback, driven by the arm twin.

Dashboard server (default port 29999) answering `ErrorID,{values},Cmd(...);` and a
feedback server (default 30004) pushing 1440-byte packets every 8 ms; formats in
hal.arms.dobot_protocol. Motion commands are queued like the controller's motion queue
and played on the SimArm (its speed factor sets the wall time). Speed model: the
command's `v` and SpeedFactor scale the move uniformly in time by s = v/100 ·
SpeedFactor/100 (velocity ·s, acceleration ·s², jerk ·s³), so its duration is the
full-speed duration / s. MovL at s=1 runs at `tcp_speed_at_100_m_s`.

Fault knobs: drop_connections, reply_delay_s, send_garbage, raise_alarm, press_estop /
release_estop, collision; ClearError clears them (a pressed e-stop first needs
releasing). Dropping the clients also stops the motion queue, so the twin never moves
unattended.
"""

from __future__ import annotations

import collections
import socket
import threading
import time

import numpy as np

from hal.arms import dobot_protocol as dp
from hal.errors import DeviceError, ProtocolError, SafetyViolation
from hal.net import close_socket
from motion.errors import MotionError
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointLimits
from simulators.arm_twin import SimArm

_MOVE_TIMEOUT_S = 3600.0  # the twin's own wall-clock bound on one queued move


class DobotEmulator:
    def __init__(self, arm: SimArm, host: str = "127.0.0.1", port: int = dp.DASHBOARD_PORT,
                 feedback_port: int = dp.FEEDBACK_PORT,
                 tcp_speed_at_100_m_s: float = dp.DEFAULT_TCP_SPEED_AT_100_M_S) -> None:
        self.arm = arm
        self.host = host
        self.port = port
        self.feedback_port = feedback_port
        self.tcp_speed_at_100_m_s = tcp_speed_at_100_m_s
        self.reply_delay_s = 0.0
        self.received: list[str] = []  # every dashboard command, as received
        self.tool_outputs: dict[int, bool] = {}
        self._tool_inputs: dict[int, bool] = {}
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._enabled = False
        self._alarms: list[int] = []
        self._estop_hw = False  # the physical button (press_estop)
        self._estop_sw = False  # EmergencyStop(1) over the dashboard
        self._collision = False
        self._speed_factor = 100
        self._next_id = 0
        self._current_id = 0
        self._queue: collections.deque = collections.deque()
        self._moving = False
        self._generation = 0  # bumped by every halt: moves queued before it are dropped
        self._move_generation = 0  # generation of the move being played
        self._drop_after_s: float | None = None
        self._garbage = {"dashboard": 0, "feedback": 0}
        self._rng = np.random.default_rng(0)
        self._clients: list[socket.socket] = []
        self._feedback_clients: list[socket.socket] = []
        self._servers: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "DobotEmulator":
        dash = self._listen(self.port)
        fb = self._listen(self.feedback_port)
        self.port, self.feedback_port = dash.getsockname()[1], fb.getsockname()[1]
        self._running.set()
        for target, args in ((self._accept, (dash, False)), (self._accept, (fb, True)),
                             (self._feedback_loop, ()), (self._motion_loop, ())):
            th = threading.Thread(target=target, args=args, daemon=True,
                                  name=f"dobot-emu-{target.__name__}")
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        self._running.clear()
        with self._wake:
            self._wake.notify_all()
        self.arm.stop()
        for s in self._servers:
            s.close()
        self._drop_all()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads.clear()
        self._servers.clear()

    def __enter__(self) -> "DobotEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(8)
        s.settimeout(0.2)  # lets the accept loop see stop()
        self._servers.append(s)
        return s

    def _accept(self, server: socket.socket, feedback: bool) -> None:
        while self._running.is_set():
            try:
                conn, _ = server.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.settimeout(None)
            with self._lock:
                (self._feedback_clients if feedback else self._clients).append(conn)
            if not feedback:
                threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                 name="dobot-emu-client").start()

    # ------------------------------------------------------------ fault knobs
    def drop_connections(self, drop_after_s: float | None = None) -> None:
        """Close every client socket now, or `drop_after_s` into the next move."""
        if drop_after_s is None:
            self._drop_all()
        else:
            with self._lock:
                self._drop_after_s = drop_after_s

    def send_garbage(self, n: int = 1, channel: str = "dashboard") -> None:
        """The next n dashboard replies (or feedback packets) are random bytes."""
        if channel not in self._garbage:
            raise ValueError(f"channel must be one of {sorted(self._garbage)}")
        with self._lock:
            self._garbage[channel] += n

    def raise_alarm(self, code: int) -> None:
        with self._lock:
            self._alarms.append(code)
            self._halt_locked()
        self.arm.inject_fault(code, f"controller alarm {code}")

    def collision(self) -> None:
        with self._lock:
            self._collision = True
            self._halt_locked()
        self.arm.inject_fault(int(dp.RobotMode.COLLISION), "collision detected")

    def press_estop(self) -> None:
        with self._lock:
            self._estop_hw = True
            self._estop_locked()
        self.arm.emergency_stop()

    def release_estop(self) -> None:
        with self._lock:
            self._estop_hw = False

    def set_tool_input(self, index: int, on: bool) -> None:
        with self._lock:
            self._tool_inputs[index] = bool(on)

    # ------------------------------------------------------------ state
    def robot_mode(self) -> int:
        with self._lock:
            return self._mode_locked()

    def _mode_locked(self) -> int:
        if self._alarms or self._estop_hw or self._estop_sw:
            return dp.RobotMode.ERROR
        if self._collision:
            return dp.RobotMode.COLLISION
        if not self._enabled:
            return dp.RobotMode.DISABLED
        if self._moving or self._queue:
            return dp.RobotMode.RUNNING
        return dp.RobotMode.ENABLED

    def _halt_locked(self) -> None:
        """Empty the motion queue and halt the twin (caller holds the lock)."""
        self._queue.clear()
        self._generation += 1
        self.arm.stop()

    def _estop_locked(self) -> None:
        if dp.ESTOP_ALARM_ID not in self._alarms:
            self._alarms.append(dp.ESTOP_ALARM_ID)
        self._enabled = False  # an e-stop disables the arm
        self._halt_locked()

    def _drop_all(self) -> None:
        with self._lock:
            socks = self._clients + self._feedback_clients
            self._clients, self._feedback_clients = [], []
            self._halt_locked()
        for s in socks:
            close_socket(s)

    # ------------------------------------------------------------ dashboard
    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        while self._running.is_set():
            try:
                chunk = conn.recv(4096)
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            # Commands carry no terminator; parameters never nest parentheses, so each
            # ')' ends one command.
            while b")" in buf:
                raw, _, buf = buf.partition(b")")
                text = (raw + b")").decode("utf-8", "replace").strip().lstrip(";").strip()
                reply = self._handle(text).encode()
                if self.reply_delay_s > 0:
                    time.sleep(self.reply_delay_s)
                with self._lock:
                    garbage = self._garbage["dashboard"] > 0
                    if garbage:
                        self._garbage["dashboard"] -= 1
                if garbage:
                    reply = self._garbage_bytes(32) + b";"
                try:
                    conn.sendall(reply)
                except OSError:
                    return
        with self._lock:
            if conn in self._clients:
                self._clients.remove(conn)
        conn.close()

    def _garbage_bytes(self, n: int) -> bytes:
        data = bytearray(self._rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        return bytes(b if b != ord(";") else 0xFF for b in data)

    def _handle(self, text: str) -> str:
        with self._lock:
            self.received.append(text)
        try:
            cmd = dp.parse_command(text)
        except ProtocolError:
            return dp.format_reply(dp.ERR_UNKNOWN_COMMAND, "", text)
        handler = getattr(self, f"_cmd_{cmd.name}", None)
        if handler is None:
            return dp.format_reply(dp.ERR_UNKNOWN_COMMAND, "", cmd.text)
        try:
            error_id, values = handler(cmd)
        except (ProtocolError, ValueError, IndexError):
            error_id, values = dp.ERR_PARAM_COUNT, ""
        return dp.format_reply(error_id, values, cmd.text)

    def _cmd_EnableRobot(self, cmd: dp.Command) -> tuple[int, str]:
        with self._lock:
            if self._estop_hw or self._estop_sw:
                return dp.ERR_ESTOP, ""
            if self._alarms:
                return dp.ERR_ALARM, ""
            self._enabled = True
        return dp.ERR_OK, ""

    def _cmd_DisableRobot(self, cmd: dp.Command) -> tuple[int, str]:
        with self._lock:
            self._enabled = False
            self._halt_locked()
        return dp.ERR_OK, ""

    def _cmd_ClearError(self, cmd: dp.Command) -> tuple[int, str]:
        with self._lock:
            if self._estop_hw or self._estop_sw:
                return dp.ERR_OK, ""  # like the controller: accepted, the alarm stays
            self._alarms.clear()
            self._collision = False
        self.arm.clear_fault()
        return dp.ERR_OK, ""

    def _cmd_SpeedFactor(self, cmd: dp.Command) -> tuple[int, str]:
        (ratio,) = cmd.args
        ratio = int(ratio)
        if not 1 <= ratio <= 100:
            return dp.ERR_FAILED, ""
        with self._lock:
            self._speed_factor = ratio
        return dp.ERR_OK, ""

    def _cmd_MovJ(self, cmd: dp.Command) -> tuple[int, str]:
        return self._queue_move(cmd, "joint")

    def _cmd_MovL(self, cmd: dp.Command) -> tuple[int, str]:
        return self._queue_move(cmd, "pose")

    def _queue_move(self, cmd: dp.Command, key: str) -> tuple[int, str]:
        if cmd.args or key not in cmd.kwargs:
            return dp.ERR_PARAM_COUNT, ""
        target = dp.parse_vector(cmd.kwargs[key], 6)
        v = int(cmd.kwargs.get("v", "100"))
        if not 1 <= v <= 100:
            return dp.ERR_FAILED, ""
        with self._wake:
            if self._estop_hw or self._estop_sw:
                return dp.ERR_ESTOP, ""
            if self._alarms or self._collision:
                return dp.ERR_ALARM, ""
            if not self._enabled:
                return dp.ERR_FAILED, ""
            self._next_id += 1
            scale = v / 100.0 * self._speed_factor / 100.0
            self._queue.append((self._next_id, key, target, scale, self._generation))
            self._wake.notify_all()
            return dp.ERR_OK, str(self._next_id)

    def _cmd_Stop(self, cmd: dp.Command) -> tuple[int, str]:
        with self._lock:
            self._halt_locked()
        return dp.ERR_OK, ""

    def _cmd_EmergencyStop(self, cmd: dp.Command) -> tuple[int, str]:
        (mode,) = cmd.args
        if int(mode) == 1:
            with self._lock:
                self._estop_sw = True
                self._estop_locked()
            self.arm.emergency_stop()
        else:
            with self._lock:
                self._estop_sw = False
        return dp.ERR_OK, ""

    def _cmd_GetAngle(self, cmd: dp.Command) -> tuple[int, str]:
        return dp.ERR_OK, ",".join(f"{x:.6f}" for x in np.degrees(self.arm.get_joint_positions()))

    def _cmd_GetPose(self, cmd: dp.Command) -> tuple[int, str]:
        return dp.ERR_OK, ",".join(f"{x:.6f}" for x in dp.pose_to_vendor(self.arm.get_tcp_pose()))

    def _cmd_RobotMode(self, cmd: dp.Command) -> tuple[int, str]:
        return dp.ERR_OK, str(self.robot_mode())

    def _cmd_GetErrorID(self, cmd: dp.Command) -> tuple[int, str]:
        with self._lock:
            alarms = list(self._alarms)
        return dp.ERR_OK, dp.format_error_ids(alarms, [[] for _ in range(6)])

    def _cmd_ToolDOInstant(self, cmd: dp.Command) -> tuple[int, str]:
        index, status = (int(a) for a in cmd.args)
        with self._lock:
            self.tool_outputs[index] = bool(status)
        return dp.ERR_OK, ""

    def _cmd_ToolDI(self, cmd: dp.Command) -> tuple[int, str]:
        (index,) = cmd.args
        with self._lock:
            return dp.ERR_OK, str(int(self._tool_inputs.get(int(index), False)))

    # ------------------------------------------------------------ motion queue
    def _motion_loop(self) -> None:
        while self._running.is_set():
            with self._wake:
                while self._running.is_set() and not self._queue:
                    self._wake.wait(0.2)
                if not self._running.is_set():
                    return
                move_id, key, target, scale, generation = self._queue.popleft()
                if generation != self._generation:
                    continue
                self._current_id, self._moving = move_id, True
                self._move_generation = generation
                drop_after, self._drop_after_s = self._drop_after_s, None
            if drop_after is not None:
                timer = threading.Timer(drop_after, self._drop_all)
                timer.daemon = True
                timer.start()
            try:
                self._play(key, target, scale, generation)
            except (MotionError, DeviceError) as exc:
                self._on_move_failed(exc)
            finally:
                with self._lock:
                    self._moving = False

    def _play(self, key: str, target: np.ndarray, scale: float, generation: int) -> None:
        q0 = self.arm.get_joint_positions()
        base = self.arm.model.limits
        limits = JointLimits(base.lower_rad, base.upper_rad, base.velocity_rad_s * scale,
                             base.acceleration_rad_s2 * scale**2, base.jerk_rad_s3 * scale**3)
        if key == "joint":
            traj = plan_joint_move(q0, np.radians(target), limits, label="MovJ")
        else:
            traj = plan_linear_move(self.arm.model, q0, dp.vendor_to_pose(target), limits,
                                    self.tcp_speed_at_100_m_s * scale, label="MovL")
        with self._lock:
            if generation != self._generation:
                return  # halted while planning
        self.arm.execute(traj, _MOVE_TIMEOUT_S)

    def _on_move_failed(self, exc: Exception) -> None:
        """A halted move ends quietly; an unreachable target raises the controller alarm."""
        if isinstance(exc, (MotionError, SafetyViolation)):
            with self._lock:
                self._alarms.append(dp.ALARM_OUT_OF_RANGE)
                self._halt_locked()

    # ------------------------------------------------------------ feedback
    def _feedback_loop(self) -> None:
        next_t = time.monotonic()
        while self._running.is_set():
            next_t += dp.FEEDBACK_PERIOD_S
            with self._lock:
                # A halt that came between dequeuing a move and the twin starting it.
                orphan = self._moving and self._move_generation != self._generation
            if orphan:
                self.arm.stop()
            packet = self._packet()
            with self._lock:
                clients = list(self._feedback_clients)
                garbage = self._garbage["feedback"] > 0 and bool(clients)
                if garbage:
                    self._garbage["feedback"] -= 1
            if garbage:
                packet = self._garbage_bytes(dp.PACKET_SIZE)
            for c in clients:
                try:
                    c.sendall(packet)
                except OSError:
                    with self._lock:
                        if c in self._feedback_clients:
                            self._feedback_clients.remove(c)
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _packet(self) -> bytes:
        q = self.arm.get_joint_positions()
        status = self.arm.get_status()
        with self._lock:
            mode = self._mode_locked()
            fb = dp.Feedback(
                robot_mode=int(mode), q_deg=np.degrees(q),
                qd_deg_s=np.degrees(status.joint_velocity_rad_s),
                tool_vector=dp.pose_to_vendor(self.arm.model.fk(q)),
                current_command_id=self._current_id, enabled=self._enabled,
                error=mode == dp.RobotMode.ERROR, collision=self._collision,
                time_stamp_ms=int(self.arm.sim.sim_time_s * 1000.0),
                speed_scaling=self._speed_factor / 100.0)
        return dp.pack_feedback(fb)
