"""Modbus RTU gripper emulator on a pty pair: Robotiq 2F-85 and DH-Robotics AG register maps.

The driver opens `port_path` (the pty's slave end) as its serial port; the emulator serves
the master end. pymodbus' own serial server opens its port by path through pyserial, and
the master end of os.openpty() has no path, so the emulator runs a small RTU server loop
on the master fd instead, with pymodbus' RTU framer and PDU classes doing the framing
and CRC; that loop is also where the byte-level fault knobs live.

Served function codes: 03 / 04 (read holding / input registers), 06 (write one register),
16 (write registers); anything else gets exception 1, an unmapped address exception 2.
Requests for another unit id are ignored (as on a shared RS-485 bus).

Jaw motion: both manuals take any position request as a target (Robotiq rPR 0–255, DH
0–1000 ‰), the fingers stopping there or on contact. With a gripper twin
(simulators.gripper_twin.SimGripper on a SimContext) a fully-closed request runs
twin.close_jaws(), a fully-open one twin.open() and any other twin.preshape(width), in a
worker thread so status polls are answered meanwhile; the vendor's object / grip state
comes from the GripResult, the position from the twin's width (so a slippery object that
slides out reads back as dropped, jaws shut). Without a twin the jaws move to the
requested position at constant speed (full stroke in `travel_s`) and never hold
anything. The register maps are written from the vendor manuals here, independently of
the drivers in hal/grippers/, so that a driver's mistake in addresses or units shows in
the tests.

Fault knobs: set_fault(code) (Robotiq: gFLT = code until a reset, rACT = 0; DH, whose basic
map has no fault register: every request answered with Modbus exception `code`; code 0
clears), `no_reply` (drop requests), `corrupt_crc` (flip the reply's CRC).
"""

from __future__ import annotations

import abc
import os
import select
import threading
import time
import tty

from pymodbus.exceptions import ModbusException
from pymodbus.framer.rtu import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu import register_message as reg

from hal.base import Gripper

ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 1, 2, 3
FRAME_GAP_S = 0.05  # silence after which a partial frame is dropped (RTU: 3.5 chars)


class ModbusError(Exception):
    """Raised by a register map to answer a Modbus exception `code`."""

    def __init__(self, code: int):
        super().__init__(f"Modbus exception {code}")
        self.code = code


class Jaws:
    """Jaw motion of the emulated gripper: the twin's when there is one, else a move to
    the requested width at constant speed (full stroke in `travel_s`). Widths in metres."""

    def __init__(self, max_opening_m: float, twin: Gripper | None, travel_s: float) -> None:
        self.max_opening_m = max_opening_m
        self.twin = twin
        self.travel_s = travel_s
        self.held = False  # closed on an object (GripResult.caught)
        self._busy = False  # a twin call is running
        self._worker: threading.Thread | None = None
        self._from_m = self._to_m = max_opening_m
        self._t0 = self._t1 = 0.0

    @property
    def moving(self) -> bool:
        return self._busy if self.twin is not None else time.monotonic() < self._t1

    def width_m(self) -> float:
        if self.twin is not None:
            return self.twin.width_m() if not self._busy else self._from_m
        now = time.monotonic()
        if now >= self._t1:
            return self._to_m
        return self._from_m + (self._to_m - self._from_m) * (now - self._t0) / (self._t1 - self._t0)

    def dropped(self) -> bool:
        """Held after a close, but the twin's object has since slid out (jaws shut)."""
        return self.held and self.twin is not None and not self._busy and (
            self.twin.width_m() == 0.0)

    def move(self, target_width_m: float) -> None:
        """Start a move; a standalone move takes over from the current width at once, a
        twin move first lets the running twin call finish (instant at infinite speed)."""
        self.join()
        w0 = self.width_m()
        self._from_m, self._to_m, self.held = w0, target_width_m, False
        if self.twin is None:
            self._t0 = time.monotonic()
            self._t1 = self._t0 + self.travel_s * abs(target_width_m - w0) / self.max_opening_m
            return
        self._busy = True
        self._worker = threading.Thread(target=self._run_twin, args=(target_width_m,),
                                        daemon=True)
        self._worker.start()

    def _run_twin(self, target_width_m: float) -> None:
        try:
            if target_width_m <= 0.0:
                self.held = self.twin.close_jaws(timeout_s=60.0).caught
            elif target_width_m >= self.max_opening_m:
                self.twin.open(timeout_s=60.0)
            else:
                self.twin.preshape(target_width_m, timeout_s=60.0)
        finally:
            self._busy = False

    def join(self) -> None:
        if self._worker is not None:
            self._worker.join()
            self._worker = None


class RegisterMap(abc.ABC):
    """The device side of one vendor's register map."""

    DEFAULT_UNIT = 1

    def __init__(self, jaws: Jaws) -> None:
        self.jaws = jaws
        self.fault = 0

    @abc.abstractmethod
    def read(self, address: int, count: int) -> list[int]: ...

    @abc.abstractmethod
    def write(self, address: int, values: list[int]) -> None: ...

    def set_fault(self, code: int) -> None:
        self.fault = code

    def check_request(self) -> None:
        """Called before every request; raise ModbusError to refuse it."""


class RobotiqMap(RegisterMap):
    """Robotiq 2F-85: output registers 0x03E8–0x03EA, status registers 0x07D0–0x07D2."""

    DEFAULT_UNIT = 9
    OUT, IN = 0x03E8, 0x07D0

    def __init__(self, jaws: Jaws, activation_s: float = 0.05) -> None:
        super().__init__(jaws)
        self.activation_s = activation_s
        self.out = [0, 0, 0]
        self.gSTA = 0
        self._activated_at: float | None = None
        self._goto = False  # a rGTO request has been taken over

    def _position(self) -> int:
        w = self.jaws.width_m() / self.jaws.max_opening_m
        return max(0, min(255, round((1.0 - w) * 255)))

    def _width(self, rPR: int) -> float:
        return self.jaws.max_opening_m * (255 - rPR) / 255

    def read(self, address: int, count: int) -> list[int]:
        if self._activated_at is not None and time.monotonic() >= self._activated_at:
            self.gSTA, self._activated_at = 3, None
        if self.OUT <= address and address + count <= self.OUT + 3:
            return self.out[address - self.OUT:address - self.OUT + count]
        if not (self.IN <= address and address + count <= self.IN + 3):
            raise ModbusError(ILLEGAL_ADDRESS)
        rACT, rGTO = self.out[0] >> 8 & 1, self.out[0] >> 11 & 1
        if self.jaws.moving:
            gOBJ = 0
        elif self.jaws.held and not self.jaws.dropped():
            gOBJ = 2  # stopped on contact while closing
        else:
            gOBJ = 3  # at the requested position (or the object was lost)
        gOBJ = gOBJ if self._goto else 0
        status = rACT | rGTO << 3 | self.gSTA << 4 | gOBJ << 6
        gPR = self.out[1] & 0xFF if self._goto else 0
        gCU = 0x0A if gOBJ == 2 else 0  # ~100 mA while squeezing
        regs = [status << 8, (self.fault & 0x0F) << 8 | gPR, self._position() << 8 | gCU]
        return regs[address - self.IN:address - self.IN + count]

    def write(self, address: int, values: list[int]) -> None:
        if not (self.OUT <= address and address + len(values) <= self.OUT + 3):
            raise ModbusError(ILLEGAL_ADDRESS)
        was_active = self.out[0] >> 8 & 1
        self.out[address - self.OUT:address - self.OUT + len(values)] = values
        rACT, rGTO = self.out[0] >> 8 & 1, self.out[0] >> 11 & 1
        if not rACT:  # reset: clears faults and the activation
            self.gSTA, self._activated_at, self._goto, self.fault = 0, None, False, 0
            return
        if not was_active:
            self.gSTA = 1
            self._activated_at = time.monotonic() + self.activation_s
            self.jaws.move(self.jaws.max_opening_m)  # the activation opens the jaws
            return
        if rGTO and self.fault == 0:
            if self.gSTA != 3:
                self.fault = 0x05  # action delayed: activation must be completed first
                return
            self._goto = True
            self.jaws.move(self._width(self.out[1] & 0xFF))


class DHMap(RegisterMap):
    """DH-Robotics AG/PGE: control 0x0100–0x0104, status 0x0200–0x0202."""

    DEFAULT_UNIT = 1
    WRITABLE = {0x0100: (0, 1, 0xA5), 0x0101: range(20, 101), 0x0103: range(0, 1001),
                0x0104: range(1, 101)}  # address → accepted values

    def __init__(self, jaws: Jaws, init_s: float = 0.05) -> None:
        super().__init__(jaws)
        self.init_s = init_s
        self.control = {0x0100: 0, 0x0101: 100, 0x0102: 0, 0x0103: 1000, 0x0104: 100}
        self._initialised_at: float | None = None

    def _initialised(self) -> bool:
        return self._initialised_at is not None and time.monotonic() >= self._initialised_at

    def _position(self) -> int:
        return max(0, min(1000, round(self.jaws.width_m() / self.jaws.max_opening_m * 1000)))

    def check_request(self) -> None:
        if self.fault:
            raise ModbusError(self.fault)

    def read(self, address: int, count: int) -> list[int]:
        if self.jaws.moving:
            state = 0
        elif self.jaws.dropped():
            state = 3
        else:
            state = 2 if self.jaws.held else 1
        regs = {**self.control, 0x0200: int(self._initialised()), 0x0201: state,
                0x0202: self._position()}
        try:
            return [regs[a] for a in range(address, address + count)]
        except KeyError:
            raise ModbusError(ILLEGAL_ADDRESS) from None

    def write(self, address: int, values: list[int]) -> None:
        for a, v in enumerate(values, start=address):
            self._write_one(a, v)

    def _write_one(self, address: int, value: int) -> None:
        if address not in self.WRITABLE:
            raise ModbusError(ILLEGAL_ADDRESS)
        if value not in self.WRITABLE[address]:
            raise ModbusError(ILLEGAL_VALUE)
        self.control[address] = value
        if address == 0x0100 and value:
            self._initialised_at = time.monotonic() + self.init_s
            self.jaws.move(self.jaws.max_opening_m)  # initialisation ends open
        elif address == 0x0103 and self._initialised():
            self.jaws.move(self.jaws.max_opening_m * value / 1000)


VENDORS = {"robotiq": RobotiqMap, "dh": DHMap}


class ModbusGripperEmulator:
    """RTU server for one emulated gripper on a fresh pty pair; `port_path` is the serial
    port the driver opens. `frames_received` logs every raw request frame (bytes)."""

    def __init__(self, vendor: str, *, twin: Gripper | None = None,
                 max_opening_m: float | None = None, unit: int | None = None,
                 travel_s: float = 0.05) -> None:
        if vendor not in VENDORS:
            raise ValueError(f"unknown vendor {vendor!r}; expected one of {sorted(VENDORS)}")
        if twin is None and max_opening_m is None:
            raise ValueError("give a gripper twin or max_opening_m")
        if twin is not None and not twin.is_connected:
            twin.connect()
        opening = twin.max_opening_m if twin is not None else float(max_opening_m)
        self.jaws = Jaws(opening, twin, travel_s)
        self.device = VENDORS[vendor](self.jaws)
        self.unit = self.device.DEFAULT_UNIT if unit is None else unit
        self.no_reply = False
        self.corrupt_crc = False
        self.frames_received: list[bytes] = []
        self._framer = FramerRTU(DecodePDU(is_server=True))
        self._master_fd = self._slave_fd = -1
        self.port_path = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def set_fault(self, code: int) -> None:
        self.device.set_fault(code)

    def start(self) -> "ModbusGripperEmulator":
        self._master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)  # no line discipline: bytes pass unchanged
        self.port_path = os.ttyname(self._slave_fd)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="modbus-gripper", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.jaws.join()
        for fd in (self._master_fd, self._slave_fd):
            if fd >= 0:
                os.close(fd)
        self._master_fd = self._slave_fd = -1

    def __enter__(self) -> "ModbusGripperEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _serve(self) -> None:
        buf, last_rx = b"", time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master_fd], [], [], 0.02)
            now = time.monotonic()
            if not ready:
                if buf and now - last_rx > FRAME_GAP_S:
                    buf = b""  # an incomplete frame followed by silence is dropped
                continue
            try:
                chunk = os.read(self._master_fd, 512)
            except OSError:  # no reader on the slave side right now
                time.sleep(0.01)
                continue
            buf, last_rx = buf + chunk, now
            try:
                used, request = self._framer.handleFrame(buf, 0, 0)
            except ModbusException:
                buf = b""
                continue
            if request is None:
                buf = buf[used:]
                continue
            self.frames_received.append(buf[:used])
            buf = buf[used:]
            if request.dev_id != self.unit or self.no_reply:
                continue
            frame = self._framer.buildFrame(self._answer(request))
            if self.corrupt_crc:
                frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
            os.write(self._master_fd, frame)

    def _answer(self, request: ModbusPDU) -> ModbusPDU:
        fc = request.function_code
        try:
            self.device.check_request()
            if fc in (0x03, 0x04):
                values = self.device.read(request.address, request.count)
                cls = reg.ReadHoldingRegistersResponse if fc == 0x03 else (
                    reg.ReadInputRegistersResponse)
                reply = cls(registers=values)
            elif fc == 0x06:
                self.device.write(request.address, list(request.registers))
                reply = reg.WriteSingleRegisterResponse(address=request.address,
                                                        registers=list(request.registers))
            elif fc == 0x10:
                self.device.write(request.address, list(request.registers))
                reply = reg.WriteMultipleRegistersResponse(address=request.address,
                                                           count=len(request.registers))
            else:
                raise ModbusError(ILLEGAL_FUNCTION)
        except ModbusError as e:
            reply = ExceptionResponse(fc, e.code)
        reply.dev_id = self.unit
        return reply
