"""Loopback frame server: owns a camera (the camera twin in `cell emulate`) and answers
trigger / fetch requests, so a camera driver in another process captures the simulated
world. The AiNSTEC fake SDK (`simulators.emulators.ainstec_sdk`) is its client.

Wire format (TCP, all integers and floats big-endian):

    request  = magic "ACAM" | command u8 | payload length u32 | payload
    reply    = magic "ACAM" | command u8 | status i32 | payload length u32 | payload

Commands (requests carry no payload):
    1 INFO     reply payload: UTF-8 JSON {"serial", "model", "width", "height"}
    2 TRIGGER  capture a frame now; empty reply payload
    3 FETCH    the last triggered frame: width u32, height u32, fx, fy, cx, cy, timestamp_s
               (f64 each), has_color u8, then depth f32 millimetres (0 = no return)
               H×W row-major, then colour H×W×3 u8 when has_color
status 0 is OK; otherwise the payload is a UTF-8 message and status the error code:
    1 unknown command, 2 FETCH before any TRIGGER, 3 capture failed, or the code set by
    the `error_code` fault knob.
Fault knobs (attributes, for tests): `error_code` (answer TRIGGER with it), `garbage`
(answer with bytes that are not a reply), `delay_s` (wait before answering).
"""

from __future__ import annotations

import json
import socket
import struct
import threading

import numpy as np

from hal.base import Frame
from hal.net import close_socket
from simulators.camera_twin import SimCamera

MAGIC = b"ACAM"
REQUEST = struct.Struct(">4sBI")
REPLY = struct.Struct(">4sBiI")
FRAME_HEADER = struct.Struct(">IIdddddB")
INFO, TRIGGER, FETCH = 1, 2, 3
ERR_UNKNOWN_COMMAND, ERR_NOT_TRIGGERED, ERR_CAPTURE_FAILED = 1, 2, 3
DEFAULT_PORT = 50200
MAX_PAYLOAD = 256 * 1024 * 1024  # far above a 1624×1240 depth + colour frame (14 MB)


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """n bytes, or ConnectionError when the peer closes first."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise ConnectionError(f"peer closed the connection after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def encode_frame(frame: Frame) -> bytes:
    k = frame.intrinsics
    header = FRAME_HEADER.pack(k.width_px, k.height_px, k.fx, k.fy, k.cx, k.cy, frame.stamp_s,
                               frame.color is not None)
    depth_mm = (np.asarray(frame.depth_m, dtype=np.float32) * np.float32(1000.0)).astype(">f4")
    color = b"" if frame.color is None else np.asarray(frame.color, dtype=np.uint8).tobytes()
    return header + depth_mm.tobytes() + color


class CameraServer:
    """Serves the camera twin `camera` on host:port (port 0 = ephemeral; see `address`), one thread per
    client, captures serialised. Connects the camera if it is not yet."""

    def __init__(self, camera: SimCamera, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> None:
        self.camera = camera
        self._listener = socket.create_server((host, port))
        self._lock = threading.Lock()
        self._last: bytes | None = None
        self._threads: list[threading.Thread] = []
        self._clients: list[socket.socket] = []
        self._stop = threading.Event()
        self.error_code: int | None = None
        self.garbage = False
        self.delay_s = 0.0
        self.n_triggers = 0

    @property
    def address(self) -> tuple[str, int]:
        return self._listener.getsockname()[:2]

    def start(self) -> CameraServer:
        if not self.camera.is_connected:
            self.camera.connect()
        self._spawn(self._accept_loop)
        return self

    def _spawn(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, daemon=True)
        t.start()
        self._threads.append(t)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:  # listener closed
                return
            self._clients.append(client)
            self._spawn(self._serve, client)

    def _serve(self, client: socket.socket) -> None:
        with client:
            try:
                while not self._stop.is_set():
                    magic, command, length = REQUEST.unpack(recv_exact(client, REQUEST.size))
                    if magic != MAGIC or length > MAX_PAYLOAD:
                        return  # not a client of this protocol: drop it
                    recv_exact(client, length)
                    status, payload = self._answer(command)
                    if self.delay_s:
                        self._stop.wait(self.delay_s)
                    if self.garbage:
                        client.sendall(b"\x00GARBAGE-NOT-A-REPLY\xff" * 4)
                    else:
                        client.sendall(REPLY.pack(MAGIC, command, status, len(payload)) + payload)
            except (ConnectionError, OSError):
                return

    def _answer(self, command: int) -> tuple[int, bytes]:
        if command == INFO:
            spec = self.camera.spec
            return 0, json.dumps({"serial": self.camera.serial, "model": spec.model,
                                  "width": spec.intrinsics.width_px,
                                  "height": spec.intrinsics.height_px}).encode()
        if command == TRIGGER:
            if self.error_code is not None:
                return self.error_code, f"camera error {self.error_code}".encode()
            with self._lock:
                try:
                    frame = self.camera.capture()
                except Exception as exc:  # reported to the client, which owns the error
                    return ERR_CAPTURE_FAILED, f"capture failed: {exc}".encode()
                self._last = encode_frame(frame)
                self.n_triggers += 1
            return 0, b""
        if command == FETCH:
            with self._lock:
                last = self._last
            if last is None:
                return ERR_NOT_TRIGGERED, b"FETCH before TRIGGER"
            return 0, last
        return ERR_UNKNOWN_COMMAND, f"unknown command {command}".encode()

    def stop(self) -> None:
        """Stop serving (the emulators' common start/stop interface)."""
        self._stop.set()
        for sock in [self._listener, *self._clients]:
            close_socket(sock)  # shutdown first: wakes a thread blocked in accept() / recv()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> CameraServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
