"""The operator control plane of a running cell: HTTP API, live events, web HMI, client.

Server (inside `cell run`): a FastAPI app on uvicorn in a background thread.
- GET  /api/status        the controller's status (state, cycle, objects_picked, attempts,
                          success_rate, end_reason, pending requests, arm readings, ...)
- POST /api/{command}     start | stop | pause | resume | estop | reset: 200 with the new
                          status; 409 {"error": "<command> refused in state <s>: ..."} when
                          the command is invalid now; 401 without the token when one is set
- GET  /api/events        server-sent events: one `data: <status JSON>` per change
- GET  /api/machine       states and transitions (cell.machine.describe_machine)
- GET  /api/detection.png the last cycle's top view (404 before the first cycle)
- GET  / and /static/...  the HMI (cell/hmi/: no external assets)
Security: loopback by default. A non-loopback bind needs a token (config `control.token`
or $CDRGP_CONTROL_TOKEN); with a token every mutating request needs
`Authorization: Bearer <token>` (401 otherwise); reads stay open. Against a web page in
the operator's browser posting to the cell: a request whose Origin is another site is
refused (403), and a loopback server answers only Host names that are loopback
(DNS rebinding).
Client: `ControlClient` (httpx), used by the `cell status|start|...` commands and tests.
"""

# No `from __future__ import annotations`: FastAPI reads the handlers' annotations, and
# `Request` is imported inside make_app (lazily, for the light client side).
import asyncio
import hmac
import ipaddress
import json
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

import httpx

if TYPE_CHECKING:
    from cell.controller import CellController

TOKEN_ENV = "CDRGP_CONTROL_TOKEN"
DEFAULT_ADDRESS = "127.0.0.1:8765"
HMI_DIR = Path(__file__).with_name("hmi")
KEEPALIVE_S = 15.0  # an SSE comment this often keeps proxies and browsers from timing out
STREAM_BACKLOG = 256  # snapshots queued per event stream
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


class ControlError(Exception):
    """The control plane cannot start as configured (bad address, no token, port taken)."""


# ---------------------------------------------------------------- addresses and tokens
@dataclass(frozen=True)
class Endpoint:
    host: str
    port: int
    token: str | None = None

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def parse_address(text: str) -> tuple[str, int]:
    """'HOST:PORT' (IPv6 as '[::1]:8765') -> (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ControlError(f"expected HOST:PORT (e.g. 127.0.0.1:8765), found {text!r}")
    return host.strip("[]"), int(port)


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_token(configured: str | None) -> str | None:
    """$CDRGP_CONTROL_TOKEN wins over the config's `control.token`; empty means none."""
    return os.environ.get(TOKEN_ENV) or configured or None


def check_bind(host: str, token: str | None) -> None:
    if not is_loopback(host) and not token:
        raise ControlError(f"refusing to serve the control API on {host}, which is not loopback, "
                           f"without a token: set control.token in the system file or "
                           f"${TOKEN_ENV}")


# ---------------------------------------------------------------- server side
class ControlPlane:
    """Joins a CellController to its HTTP clients: status snapshots, change
    notifications for the event streams (from the controller's threads into the server's
    event loop) and the latest detection picture."""

    def __init__(self, controller: "CellController", token: str | None = None,
                 loopback_only: bool = True):
        self.controller = controller
        self.token = token
        self.loopback_only = loopback_only
        self.closing = False
        self._lock = threading.Lock()
        self._picture: bytes | None = None
        self._picture_cycle: int | None = None
        self._subscribers: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = set()
        controller.listeners.append(self.notify)

    def status(self, with_arm: bool = True) -> dict:
        with self._lock:
            picture = self._picture_cycle
        return self.controller.status(with_arm) | {"picture_cycle": picture,
                                                   "token_required": self.token is not None}

    def set_picture(self, png: bytes, cycle: int) -> None:
        with self._lock:
            self._picture, self._picture_cycle = png, cycle
        self.notify()

    def picture(self) -> bytes | None:
        with self._lock:
            return self._picture

    def notify(self) -> None:
        """Hand every event stream a snapshot of this change; callable from any thread
        (the controller's, under its lock), never blocks, reads no device."""
        with self._lock:
            subs = list(self._subscribers)
        if not subs and not self.closing:
            return
        snapshot = None if self.closing else self.status(with_arm=False)
        for loop, queue in subs:
            try:
                loop.call_soon_threadsafe(_offer, queue, snapshot)
            except RuntimeError:  # that stream's loop has closed
                pass

    def subscribe(self) -> tuple[asyncio.AbstractEventLoop, asyncio.Queue]:
        entry = (asyncio.get_running_loop(), asyncio.Queue(maxsize=STREAM_BACKLOG))
        with self._lock:
            self._subscribers.add(entry)
        return entry

    def unsubscribe(self, entry) -> None:
        with self._lock:
            self._subscribers.discard(entry)

    def close(self) -> None:
        self.closing = True
        self.notify()

    def authorized(self, header: str | None) -> bool:
        if self.token is None:
            return True
        scheme, _, given = (header or "").partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(given.encode(), self.token.encode())


def _offer(queue: asyncio.Queue, snapshot: dict | None) -> None:
    """In the stream's loop: queue a snapshot; a client that fell behind loses the oldest."""
    if queue.full():
        queue.get_nowait()
    queue.put_nowait(snapshot)


def make_app(plane: ControlPlane):
    """The FastAPI app serving `plane`."""
    # Imported here: the client commands (`cell status`, ...) need none of the server.
    from fastapi import FastAPI, Request
    from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
    from fastapi.staticfiles import StaticFiles

    from cell.controller import COMMANDS, CommandRefused
    from cell.machine import describe_machine

    app = FastAPI(title="cdrgp cell control", docs_url=None, redoc_url=None, openapi_url=None)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        host = urlsplit(f"//{request.headers.get('host', '')}").hostname or ""
        if plane.loopback_only and not is_loopback(host):
            return JSONResponse({"error": f"host {host!r} refused: this server answers loopback "
                                          f"names only"}, status_code=403)
        origin = request.headers.get("origin")
        if origin and urlsplit(origin).netloc != request.headers.get("host"):
            return JSONResponse({"error": f"cross-origin request from {origin} refused"},
                                status_code=403)
        return await call_next(request)

    @app.get("/api/status")
    def status():
        return plane.status()

    @app.get("/api/machine")
    def machine():
        return describe_machine()

    @app.get("/api/detection.png")
    def detection():
        png = plane.picture()
        if png is None:
            return JSONResponse({"error": "no cycle has finished yet"}, status_code=404)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/api/events")
    async def events(request: Request):
        async def stream():
            entry = plane.subscribe()  # before the first snapshot: no change falls between
            try:
                yield f"data: {json.dumps(plane.status(with_arm=False) | {'arm': await arm()})}\n\n"
                last = None
                while not plane.closing:
                    try:
                        snapshot = await asyncio.wait_for(entry[1].get(), KEEPALIVE_S)
                    except asyncio.TimeoutError:
                        if await request.is_disconnected():
                            return
                        yield ": keepalive\n\n"
                        continue
                    if snapshot is None:  # the server is closing
                        return
                    if snapshot == last:
                        continue
                    last = snapshot
                    yield f"data: {json.dumps(snapshot | {'arm': await arm()})}\n\n"
            finally:
                plane.unsubscribe(entry)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    async def arm():
        # a driver's status read may wait on its link: not in the event loop
        return await asyncio.to_thread(plane.controller.arm_status)

    def make_command(name: str):
        # Sync handlers run in the server's thread pool: an e-stop never waits on another
        # request, and a reset's clear_fault() blocks only its own request.
        def handler(request: Request):
            if not plane.authorized(request.headers.get("authorization")):
                return JSONResponse({"error": f"{name} refused: missing or wrong token "
                                              f"(Authorization: Bearer <token>)"},
                                    status_code=401, headers={"WWW-Authenticate": "Bearer"})
            try:
                plane.controller.command(name)
            except CommandRefused as exc:
                return JSONResponse({"error": str(exc), "state": exc.state.value}, status_code=409)
            return plane.status()

        return handler

    for name in COMMANDS:
        app.post(f"/api/{name}", name=name)(make_command(name))

    @app.get("/")
    def index():
        return FileResponse(HMI_DIR / "index.html", headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=HMI_DIR), name="static")
    return app


class ControlServer:
    """uvicorn serving a ControlPlane from a daemon thread. The socket is bound here, in
    the caller's thread, so a taken port fails before anything starts."""

    def __init__(self, plane: ControlPlane, host: str, port: int):
        import uvicorn

        self.plane = plane
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise ControlError(f"cannot serve the control API on {host}:{port}: "
                               f"{exc.strerror or exc}") from exc
        self.host, self.port = host, self._sock.getsockname()[1]
        # log_config=None: uvicorn must not configure logging (that closes cell.log's handler)
        config = uvicorn.Config(make_app(plane), log_config=None, log_level="warning",
                                access_log=False, lifespan="off", timeout_graceful_shutdown=2)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="cell-control-http", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10.0
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.close()
                raise ControlError(f"the control API on {host}:{port} did not start")
            time.sleep(0.01)

    @property
    def url(self) -> str:
        return f"http://{Endpoint(self.host, self.port).address}"

    def close(self) -> None:
        self.plane.close()
        self._server.should_exit = True
        self._thread.join(timeout=5.0)
        self._sock.close()


def serve(controller: "CellController", endpoint: Endpoint) -> ControlServer:
    """Check the bind policy and serve `controller` on `endpoint` (port 0: a free one)."""
    check_bind(endpoint.host, endpoint.token)
    plane = ControlPlane(controller, endpoint.token, loopback_only=is_loopback(endpoint.host))
    return ControlServer(plane, endpoint.host, endpoint.port)


# ---------------------------------------------------------------- client side
class Unreachable(Exception):
    """No control API answers at the address."""


class Refused(Exception):
    """The cell refused a command (HTTP 409: invalid in its state; 401/403: not allowed)."""

    def __init__(self, message: str, status_code: int, state: str | None):
        super().__init__(message)
        self.status_code, self.state = status_code, state


class ControlClient:
    def __init__(self, address: str, token: str | None = None, timeout_s: float = 10.0):
        host, port = parse_address(address)
        self.base = f"http://{Endpoint(host, port).address}"
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        # a reset waits for the driver's clear_fault(): allow it time
        self._http = httpx.Client(base_url=self.base, headers=headers, timeout=timeout_s)

    def _request(self, method: str, path: str) -> httpx.Response:
        try:
            return self._http.request(method, path)
        except httpx.TransportError as exc:
            raise Unreachable(f"no cell control API at {self.base} ({type(exc).__name__}: {exc}); "
                              f"is `cell run` running there?") from exc

    def status(self) -> dict:
        r = self._request("GET", "/api/status")
        r.raise_for_status()
        return r.json()

    def command(self, name: str) -> dict:
        r = self._request("POST", f"/api/{name}")
        if r.status_code in (401, 403, 409):
            body = r.json()
            raise Refused(body.get("error", r.text), r.status_code, body.get("state"))
        r.raise_for_status()
        return r.json()

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "ControlClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
