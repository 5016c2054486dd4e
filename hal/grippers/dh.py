"""DH-Robotics AG / PGE parallel grippers (AG-95 …) over Modbus RTU (user manual, "Modbus-RTU
control" register map; the PGE manual uses the same map).

Line: RS-485, 115200 baud 8N1, default unit id 1. Registers are read with FC03 and written
with FC06 (one register per request):
  0x0100 initialisation: write 1 (init: find the stroke limits) or 0xA5 (full
         re-initialisation, recalibrates); the jaws move during it
  0x0101 force, 20–100 %
  0x0103 position request, 0–1000 ‰ of the stroke, 1000 = fully open; writing it starts
         the motion
  0x0104 speed, 1–100 %
  0x0200 initialisation state (read only): 0 not initialised, 1 initialised
  0x0201 grip state (read only): 0 fingers moving, 1 reached the position (no object),
         2 object caught, 3 object dropped after being caught
  0x0202 position feedback (read only), ‰ as in 0x0103
The basic map has no fault register: a gripper that cannot serve a request answers a
Modbus exception, which the shared client raises as DeviceFault with the exception code.

Width: width = max_opening_m · position / 1000 (the stroke is specified linearly in ‰);
any position is a target (open 1000, close 0, a pre-shape the ‰ of its width, rounded:
0.1 mm on the AG-95).
"""

from __future__ import annotations

from hal.errors import ProtocolError
from hal.grippers.modbus_rtu import JawStatus, ModbusGripper
from hal.registry import register

REG_INIT, REG_FORCE, REG_POSITION, REG_SPEED = 0x0100, 0x0101, 0x0103, 0x0104
REG_INIT_STATE = 0x0200  # followed by grip state (0x0201) and position (0x0202)
INIT, FULL_INIT = 0x01, 0xA5
POS_CLOSED, POS_OPEN = 0, 1000
POS_TOL = 10  # ‰: a "reached" state this far from the request is stale (not taken over yet)
MOVING, REACHED, CAUGHT, DROPPED = 0, 1, 2, 3
_STATE_REASON = {MOVING: "fingers moving (grip state 0)",
                 REACHED: "reached the position, no object (grip state 1)",
                 CAUGHT: "object caught (grip state 2)",
                 DROPPED: "object dropped after being caught (grip state 3)"}


@register("gripper", "dh_modbus")
class DHGripper(ModbusGripper):
    """Options besides ModbusGripper's: full_init (default false: 0x0100 = 1, else 0xA5)."""

    DEFAULT_UNIT = 1

    class Options(ModbusGripper.Options):
        full_init: bool = False

    def __init__(self, spec, options: dict, sim=None) -> None:
        super().__init__(spec, options, sim)
        self.full_init = self.opts.full_init
        self._requested = POS_OPEN

    def position_to_width(self, permille: int) -> float:
        return self.spec.max_opening_m * permille / POS_OPEN

    def width_to_position(self, width_m: float) -> int:
        """The ‰ request of an opening (inverse of position_to_width, clamped to 0–1000)."""
        return max(POS_CLOSED, min(POS_OPEN, round(POS_OPEN * width_m / self.spec.max_opening_m)))

    def _activate(self, timeout_s: float) -> None:
        self.bus.write_register(REG_INIT, FULL_INIT if self.full_init else INIT)
        self._wait_until(lambda: self.bus.read_holding(REG_INIT_STATE, 1)[0] == 1,
                         "DH initialisation (0x0200 = 1)", timeout_s)
        self.bus.write_register(REG_FORCE, max(20, min(100, round(self.force_pct))))
        self.bus.write_register(REG_SPEED, max(1, min(100, round(self.speed_pct))))

    def _request_position(self, width_m: float) -> None:
        self._requested = self.width_to_position(width_m)
        self.bus.write_register(REG_POSITION, self._requested)

    def _read_status(self) -> JawStatus:
        _, state, position = self.bus.read_holding(REG_INIT_STATE, 3)
        if state not in _STATE_REASON or not 0 <= position <= POS_OPEN:
            raise ProtocolError(f"DH status out of range: grip state {state}, "
                                f"position {position} ‰")
        # Stale: "reached" far from the request, or "caught" short of a wider request
        # (moving away from an object catches nothing: the state is the last move's).
        stale = ((state == REACHED and abs(position - self._requested) > POS_TOL)
                 or (state == CAUGHT and position < self._requested - POS_TOL))
        return JawStatus(moving=state == MOVING or stale, object_held=state == CAUGHT,
                         width_m=self.position_to_width(position), reason=_STATE_REASON[state])
