"""Modbus RTU over RS-485 for the serial grippers, and the Gripper logic they share.

Protocol facts used (Modbus over serial line V1.02): an RTU frame is
`unit id | function code | data | CRC-16` (CRC low byte first, polynomial 0xA001, seed
0xFFFF); the master sends one request and waits for one reply; a server that refuses a
request answers `function code | 0x80` plus a one-byte exception code (1 illegal function,
2 illegal data address, 3 illegal data value, 4 server device failure, 6 busy). Registers
are 16-bit big-endian. pymodbus (ModbusSerialClient, RTU framer) speaks this on pyserial.

Errors (hal.errors): no reply within `timeout_s` → DeviceTimeout; bytes that are no valid
frame (CRC mismatch, garbage) → ProtocolError; a Modbus exception reply → DeviceFault with
the exception code; the port cannot be opened or drops → ConnectionLost.

Vendor drivers subclass ModbusGripper and define only their register map: activation,
the position request (any opening: fully open, fully closed, or a pre-shape in between)
and the decoding of one status read (JawStatus).
"""

from __future__ import annotations

import abc
import logging
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Sequence

from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.framer import FramerType
from pymodbus.framer.rtu import FramerRTU
from pymodbus.pdu import ModbusPDU
from pydantic import Field

from hal.base import GripResult, Gripper
from hal.errors import ConnectionLost, DeviceFault, DeviceTimeout, ProtocolError
from hal.options import DriverOptions, FilePath, TimeoutS, parse_options
from hal.specs import GripperSpec

# pymodbus logs every missing reply at ERROR level; the driver raises a typed error instead,
# so its log is quiet unless the application configured it.
if logging.getLogger("pymodbus").level == logging.NOTSET:
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

MODBUS_EXCEPTIONS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                     4: "server device failure", 5: "acknowledge", 6: "server device busy",
                     8: "memory parity error", 10: "gateway path unavailable",
                     11: "gateway target failed to respond"}


@dataclass(frozen=True)
class RTUOptions:
    """Serial line and unit of one gripper (from the driver's `options`)."""

    port: str
    unit: int
    baudrate: int = 115200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8
    timeout_s: float = 0.5  # per request: how long to wait for the reply


class ModbusRTUClient:
    """One unit on an RTU line: holding register reads and writes with typed errors."""

    def __init__(self, opts: RTUOptions) -> None:
        self.opts = opts
        self._rx = b""  # raw bytes of the current reply, kept to tell garbage from silence
        # retries=0: one request waits at most timeout_s, so callers can bound their calls.
        self._client = ModbusSerialClient(
            opts.port, framer=FramerType.RTU, baudrate=opts.baudrate, parity=opts.parity,
            stopbits=opts.stopbits, bytesize=opts.bytesize, timeout=opts.timeout_s, retries=0,
            trace_packet=self._trace)

    def _trace(self, sending: bool, data: bytes) -> bytes:
        """pymodbus hook on every packet: remember what the current reply brought."""
        self._rx = b"" if sending else data
        return data

    def open(self) -> None:
        if not self._client.connect():
            raise ConnectionLost(f"cannot open serial port {self.opts.port}")

    def close(self) -> None:
        self._client.close()

    def read_holding(self, address: int, count: int) -> list[int]:
        return self._registers(self._call("read_holding_registers", address, count=count),
                               address, count)

    def write_register(self, address: int, value: int) -> None:
        self._call("write_register", address, value=value)

    def write_registers(self, address: int, values: Sequence[int]) -> None:
        self._call("write_registers", address, values=list(values))

    def _call(self, method: str, address: int, **kwargs) -> ModbusPDU:
        where = f"unit {self.opts.unit} on {self.opts.port}, {method} at 0x{address:04X}"
        try:
            reply = getattr(self._client, method)(address, device_id=self.opts.unit, **kwargs)
        except ConnectionException as e:
            raise ConnectionLost(f"serial link lost ({where}): {e}") from None
        except ModbusIOException:
            raise self._no_valid_reply(where) from None
        except ModbusException as e:
            raise ProtocolError(f"bad Modbus reply ({where}): {e}") from None
        if reply.isError():
            code = int(reply.exception_code)
            raise DeviceFault(f"Modbus exception '{MODBUS_EXCEPTIONS.get(code, 'unknown')}' "
                              f"({where})", code=code)
        return reply

    def _no_valid_reply(self, where: str) -> Exception:
        raw = self._rx
        if not raw:
            return DeviceTimeout(f"no reply within {self.opts.timeout_s:.3f} s ({where})")
        if len(raw) >= 4 and not FramerRTU.check_CRC(raw[:-2], int.from_bytes(raw[-2:], "big")):
            return ProtocolError(f"reply failed the RTU CRC check ({where}): {raw.hex(' ')}")
        return ProtocolError(f"reply is no valid RTU frame ({where}): {raw.hex(' ')}")

    @staticmethod
    def _registers(reply: ModbusPDU, address: int, count: int) -> list[int]:
        regs = list(getattr(reply, "registers", []))
        if len(regs) != count:
            raise ProtocolError(f"asked for {count} registers at 0x{address:04X}, "
                                f"got {len(regs)}")
        return regs


@dataclass(frozen=True)
class JawStatus:
    """One status read, in SI units."""

    moving: bool
    object_held: bool  # the jaws stopped on an object while closing
    width_m: float  # opening between the pads
    reason: str  # what the vendor status says, for last_reason


class ModbusGripper(Gripper):
    """Open/close/pre-shape with polling until the motion is done, latched faults, width
    readback.

    Options: the RTUOptions fields (port required, unit default DEFAULT_UNIT, the
    vendor's factory id), speed_pct (default 100), force_pct (default 100), poll_s
    (status poll period, default 0.01 s)."""

    DEFAULT_UNIT = 1
    PRESHAPE = True  # a position request (Robotiq rPR, DH position register)

    class Options(DriverOptions):
        port: Annotated[FilePath, Field(min_length=1)]  # the serial device, e.g. /dev/ttyUSB0
        unit: Annotated[int, Field(ge=1, le=247)] | None = None  # Modbus slave ids: 1..247
        baudrate: Annotated[int, Field(ge=1200, le=921_600)] = 115200
        parity: Literal["N", "E", "O"] = "N"
        stopbits: Literal[1, 2] = 1
        bytesize: Literal[7, 8] = 8
        timeout_s: TimeoutS = 0.5
        speed_pct: Annotated[float, Field(ge=0, le=100)] = 100.0
        force_pct: Annotated[float, Field(ge=0, le=100)] = 100.0
        poll_s: Annotated[float, Field(gt=0, le=1.0)] = 0.01

    def __init__(self, spec: GripperSpec, options: dict, sim=None) -> None:
        super().__init__()
        self.spec = spec
        self.opts = parse_options(self.Options, options, f"{type(self).__name__} Modbus RTU")
        o = self.opts
        self.bus = ModbusRTUClient(RTUOptions(
            port=o.port, unit=self.DEFAULT_UNIT if o.unit is None else o.unit,
            baudrate=o.baudrate, parity=o.parity, stopbits=o.stopbits, bytesize=o.bytesize,
            timeout_s=o.timeout_s))
        self.speed_pct = o.speed_pct
        self.force_pct = o.force_pct
        self.poll_s = o.poll_s
        self.last_reason = ""
        self._fault: DeviceFault | None = None

    @property
    def max_opening_m(self) -> float:
        return self.spec.max_opening_m

    # ------------------------------------------------ vendor register map
    @abc.abstractmethod
    def _activate(self, timeout_s: float) -> None:
        """Bring the gripper to a state that accepts motion requests (blocking)."""

    @abc.abstractmethod
    def _request_position(self, width_m: float) -> None:
        """Send the request to move the jaws to an opening of `width_m` (0: fully closed,
        max_opening_m: fully open) with speed_pct / force_pct; closing stops on contact."""

    @abc.abstractmethod
    def _read_status(self) -> JawStatus:
        """Read the status registers; raises DeviceFault on a vendor fault code."""

    # ------------------------------------------------ shared logic
    def _connect(self, timeout_s: float) -> None:
        self.bus.open()
        try:
            self._guard(lambda: self._activate(timeout_s))
        except Exception:
            self.bus.close()
            raise

    def _close(self) -> None:
        self.bus.close()

    def open(self, timeout_s: float = 3.0) -> None:
        self._move(self.max_opening_m, timeout_s)

    def _preshape(self, width_m: float, timeout_s: float) -> None:
        self._move(width_m, timeout_s)

    def close_jaws(self, timeout_s: float = 3.0) -> GripResult:
        status = self._move(0.0, timeout_s)
        return GripResult(caught=status.object_held, width_m=status.width_m)

    def width_m(self) -> float:
        self._require_connected()
        status = self._guard(self._read_status)
        self.last_reason = status.reason
        return status.width_m

    @property
    def faulted(self) -> bool:
        return self._fault is not None

    def clear_fault(self, timeout_s: float = 5.0) -> None:
        """Re-activate after a fault (the jaws move: activation runs them through their
        stroke); raises DeviceFault if the gripper stays faulted."""
        self._require_connected()
        self._fault = None
        self._guard(lambda: self._activate(timeout_s))

    def _move(self, width_m: float, timeout_s: float) -> JawStatus:
        self._require_connected()
        if self._fault is not None:
            raise DeviceFault(f"gripper is faulted, call clear_fault() first: {self._fault}",
                              code=self._fault.code)
        deadline = time.monotonic() + timeout_s
        self._guard(lambda: self._request_position(width_m))
        status = self._guard(lambda: self._wait_stopped(deadline))
        self.last_reason = status.reason
        return status

    def _wait_stopped(self, deadline: float) -> JawStatus:
        # `moving` is the vendor's own judgement, including "request not taken over yet".
        while True:
            status = self._read_status()
            if not status.moving:
                return status
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"jaws still moving at the timeout ({status.reason})")
            time.sleep(self.poll_s)

    def _guard(self, fn):
        """Run fn; a DeviceFault latches until clear_fault()."""
        try:
            return fn()
        except DeviceFault as e:
            self._fault = e
            raise

    def _wait_until(self, done, what: str, timeout_s: float) -> None:
        """Poll `done()` (a register read) until true; DeviceTimeout after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"{what} not finished within {timeout_s:.3f} s")
            time.sleep(self.poll_s)

