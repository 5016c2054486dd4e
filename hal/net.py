"""TCP client helpers shared by the socket drivers (hal.arms.dobot, hal.arms.elite): every
call is bounded by a deadline (time.monotonic()) and raises hal.errors types."""

from __future__ import annotations

import socket
import time

from hal.errors import ConnectionLost, DeviceTimeout

BACKOFF_START_S, BACKOFF_MAX_S = 0.1, 1.0
MAX_READ_S = 1.0  # one blocking connect / recv waits at most this long


def connect_with_backoff(host: str, port: int, deadline: float, device: str) -> socket.socket:
    """Connect (TCP_NODELAY), retrying with exponential back-off (0.1 s doubling to 1 s)
    until `deadline`; then DeviceTimeout naming `device` and host:port."""
    delay, last = BACKOFF_START_S, None
    while True:
        try:
            sock = socket.create_connection(
                (host, port), timeout=max(0.05, min(MAX_READ_S, deadline - time.monotonic())))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return sock
        except OSError as exc:
            last = exc
        left = deadline - time.monotonic()
        if left <= 0:
            raise DeviceTimeout(f"{device} at {host}:{port} did not accept a connection in "
                                f"time: {last}")
        time.sleep(min(delay, left))
        delay = min(2 * delay, BACKOFF_MAX_S)


def recv_before(sock: socket.socket, deadline: float, peer: str, what: str,
                bufsize: int = 4096) -> bytes:
    """The next bytes from `sock` (never empty), read in waits of at most MAX_READ_S until
    `deadline`: DeviceTimeout then, ConnectionLost when the peer closes. `what` (the
    request waiting) and `peer` name the call in the message."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise DeviceTimeout(f"{what}: no reply from {peer} within the timeout")
        sock.settimeout(min(left, MAX_READ_S))
        try:
            data = sock.recv(bufsize)
        except TimeoutError:
            continue
        if not data:
            raise ConnectionLost(f"{what}: {peer} closed the connection")
        return data


def close_socket(sock: socket.socket) -> None:
    """Close a link from either end; shutdown() first wakes a thread blocked in recv on it,
    which close() alone does not."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass  # already disconnected
    sock.close()
