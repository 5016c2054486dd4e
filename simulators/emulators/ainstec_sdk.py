"""A fake AiNSTEC SDK module implementing the adapter `hal.cameras.ainstec` expects
(`list_devices`, `open` → device with `serial`, `trigger`, `fetch`, `close`), serving
twin frames from a loopback `simulators.emulators.camera_server.CameraServer`.

Use it with camera options `sdk_module: simulators.emulators.ainstec_sdk` and
`sdk_options: {host: 127.0.0.1, port: <the server's port>}`. Like a vendor SDK it raises
its own exceptions: `SdkError` (with the camera's integer `code`), `SdkProtocolError`
(a ValueError: an answer it cannot parse), `TimeoutError`, `ConnectionError`.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

import numpy as np

from simulators.emulators.camera_server import (DEFAULT_PORT, FETCH, FRAME_HEADER, INFO, MAGIC,
                                                REPLY, REQUEST, TRIGGER, recv_exact)

DEFAULT_HOST = "127.0.0.1"


class SdkError(Exception):
    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class SdkProtocolError(ValueError):
    """The camera's answer does not follow the wire format."""


@dataclass(frozen=True)
class Capture:
    depth_mm: np.ndarray
    color: np.ndarray | None
    fx: float
    fy: float
    cx: float
    cy: float
    timestamp_s: float


class _Connection:
    def __init__(self, host: str, port: int, timeout_s: float):
        self.sock: socket.socket | None = socket.create_connection((host, port), timeout=timeout_s)

    def request(self, command: int, timeout_s: float) -> bytes:
        """The payload of the reply to `command`; SdkError on a non-zero status."""
        if self.sock is None:
            raise ConnectionError("connection closed after an earlier timeout or protocol error")
        try:
            self.sock.settimeout(timeout_s)
            self.sock.sendall(REQUEST.pack(MAGIC, command, 0))
            magic, echoed, status, length = REPLY.unpack(recv_exact(self.sock, REPLY.size))
            if magic != MAGIC or echoed != command:
                raise SdkProtocolError(f"reply header {magic!r}/{echoed} does not answer command "
                                       f"{command} (expected magic {MAGIC!r})")
            payload = recv_exact(self.sock, length)
        except (TimeoutError, SdkProtocolError):
            self.close()  # a late or unparsable reply leaves the stream out of step
            raise
        if status != 0:
            raise SdkError(payload.decode(errors="replace"), status)
        return payload

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _info(conn: _Connection, timeout_s: float) -> dict:
    try:
        info = json.loads(conn.request(INFO, timeout_s))
        return {"serial": str(info["serial"]), "model": str(info.get("model", ""))}
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        raise SdkProtocolError(f"INFO reply is not the expected JSON: {exc}") from None


def list_devices(timeout_s: float = 2.0, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> list[str]:
    conn = _Connection(host, int(port), timeout_s)
    try:
        return [_info(conn, timeout_s)["serial"]]
    finally:
        conn.close()


class Device:
    def __init__(self, conn: _Connection, serial: str):
        self._conn = conn
        self.serial = serial

    def trigger(self, timeout_s: float) -> None:
        self._conn.request(TRIGGER, timeout_s)

    def fetch(self, timeout_s: float) -> Capture:
        return decode_capture(self._conn.request(FETCH, timeout_s))

    def close(self) -> None:
        self._conn.close()


def open(serial: str, timeout_s: float = 2.0, host: str = DEFAULT_HOST,  # noqa: A001 (SDK API name)
         port: int = DEFAULT_PORT) -> Device:
    conn = _Connection(host, int(port), timeout_s)
    try:
        found = _info(conn, timeout_s)["serial"]
        if serial and serial != found:
            raise SdkError(f"no camera with serial {serial!r} (server has {found!r})", 404)
    except BaseException:
        conn.close()
        raise
    return Device(conn, found)


def decode_capture(payload: bytes) -> Capture:
    if len(payload) < FRAME_HEADER.size:
        raise SdkProtocolError(f"frame payload of {len(payload)} bytes is shorter than its header")
    w, h, fx, fy, cx, cy, stamp_s, has_color = FRAME_HEADER.unpack_from(payload)
    n_depth, n_color = 4 * w * h, (3 * w * h if has_color else 0)
    if len(payload) != FRAME_HEADER.size + n_depth + n_color:
        raise SdkProtocolError(f"frame payload is {len(payload)} bytes; a {w}×{h} frame "
                               f"{'with' if has_color else 'without'} colour needs "
                               f"{FRAME_HEADER.size + n_depth + n_color}")
    body = memoryview(payload)[FRAME_HEADER.size:]
    depth = np.frombuffer(body[:n_depth], dtype=">f4").reshape(h, w).astype(np.float32)
    color = np.frombuffer(body[n_depth:], dtype=np.uint8).reshape(h, w, 3).copy() if has_color else None
    return Capture(depth, color, fx, fy, cx, cy, stamp_s)
