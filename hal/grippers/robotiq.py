"""Robotiq 2F-85 over Modbus RTU (instruction manual, "Control" and "Modbus RTU" sections).

Line: RS-485, 115200 baud 8N1, default unit id 9.
Robot output (gripper input) registers, written with FC16 from 0x03E8, three registers:
  0x03E8 high byte ACTION REQUEST: bit 0 rACT (activate), bit 3 rGTO (go to rPR),
         bit 4 rATR (automatic release); low byte reserved
  0x03E9 low byte rPR, position request 0 (open) … 255 (closed)
  0x03EA high byte rSP speed 0–255, low byte rFR force 0–255
Robot input (gripper status) registers, read with FC03 from 0x07D0, three registers:
  0x07D0 high byte GRIPPER STATUS: bit 0 gACT, bit 3 gGTO, bits 4–5 gSTA (0 reset,
         1 activating, 3 activation complete), bits 6–7 gOBJ (0 fingers moving, 1 stopped
         on contact while opening, 2 stopped on contact while closing, 3 at the requested
         position: no object, or the object was lost)
  0x07D1 high byte FAULT STATUS (low nibble gFLT, high nibble kFLT), low byte gPR (echo
         of the position request)
  0x07D2 high byte gPO (position 0–255), low byte gCU (current, ~10 mA per count)
Activation: write rACT = 0 (reset, also clears faults), then rACT = 1, poll until gSTA = 3.
Motion: write rACT | rGTO with rPR / rSP / rFR; it is done when gPR echoes rPR and gOBJ ≠ 0.
Any rPR is a target (the fingers stop there, or earlier on contact): open is 0, close 255,
a pre-shape the byte of its width.

Width: linear in the position byte, width = max_opening_m · (255 − gPO) / 255 (and a
requested width to rPR the same way, rounded to the nearest count, 0.33 mm). The real
2F-85 stroke is close to linear but its pads meet a little before 255; the map is an
uncalibrated approximation, good enough for "something is held" and slip checks.
"""

from __future__ import annotations

from hal.errors import DeviceFault
from hal.grippers.modbus_rtu import JawStatus, ModbusGripper
from hal.registry import register

OUTPUT_REG = 0x03E8
INPUT_REG = 0x07D0
R_ACT, R_GTO = 0x01, 0x08  # ACTION REQUEST bits
POS_OPEN, POS_CLOSED = 0, 255
G_STA_ACTIVATED = 3
G_OBJ_MOVING, G_OBJ_CONTACT_OPENING, G_OBJ_CONTACT_CLOSING, G_OBJ_AT_POSITION = 0, 1, 2, 3
FAULTS = {
    0x05: "action delayed, activation must be completed first",
    0x07: "the activation bit must be set before an action",
    0x08: "maximum operating temperature exceeded",
    0x09: "no communication for at least 1 s",
    0x0A: "under minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal fault",
    0x0D: "activation fault",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}
_OBJ_REASON = {
    G_OBJ_MOVING: "fingers moving (gOBJ 0)",
    G_OBJ_CONTACT_OPENING: "fingers stopped on contact while opening (gOBJ 1)",
    G_OBJ_CONTACT_CLOSING: "object detected while closing (gOBJ 2)",
    G_OBJ_AT_POSITION: "fingers at the requested position: no object, or it was lost (gOBJ 3)",
}


def pct_to_byte(pct: float) -> int:
    """0–100 % → the 0–255 rSP / rFR byte."""
    return max(0, min(255, round(pct / 100.0 * 255)))


@register("gripper", "robotiq_modbus")
class RobotiqGripper(ModbusGripper):
    DEFAULT_UNIT = 9

    def __init__(self, spec, options: dict, sim=None) -> None:
        super().__init__(spec, options, sim)
        self._requested = POS_OPEN

    def position_to_width(self, gPO: int) -> float:
        return self.spec.max_opening_m * (POS_CLOSED - gPO) / POS_CLOSED

    def width_to_position(self, width_m: float) -> int:
        """The rPR byte of an opening (inverse of position_to_width, clamped to 0–255)."""
        share = width_m / self.spec.max_opening_m
        return max(POS_OPEN, min(POS_CLOSED, round(POS_CLOSED * (1.0 - share))))

    def _activate(self, timeout_s: float) -> None:
        self.bus.write_registers(OUTPUT_REG, [0, 0, 0])  # rACT = 0: reset, clears faults
        self.bus.write_registers(OUTPUT_REG, [R_ACT << 8, 0, 0])

        def activated() -> bool:
            gSTA = (self._status_registers()[0] >> 12) & 0x3
            return gSTA == G_STA_ACTIVATED

        self._wait_until(activated, "Robotiq activation (gSTA 3)", timeout_s)

    def _request_position(self, width_m: float) -> None:
        self._requested = self.width_to_position(width_m)
        speed_force = pct_to_byte(self.speed_pct) << 8 | pct_to_byte(self.force_pct)
        self.bus.write_registers(OUTPUT_REG, [(R_ACT | R_GTO) << 8, self._requested, speed_force])

    def _status_registers(self) -> list[int]:
        """The three status registers; a non-zero gFLT raises DeviceFault with it."""
        regs = self.bus.read_holding(INPUT_REG, 3)
        gFLT = (regs[1] >> 8) & 0x0F
        if gFLT:
            raise DeviceFault(f"Robotiq gripper fault: {FAULTS.get(gFLT, 'unknown gFLT')}",
                              code=gFLT)
        return regs

    def _read_status(self) -> JawStatus:
        regs = self._status_registers()
        status = regs[0] >> 8
        gOBJ, gGTO = status >> 6, (status >> 3) & 1
        gPR, gPO = regs[1] & 0xFF, regs[2] >> 8
        moving = bool(gGTO) and (gPR != self._requested or gOBJ == G_OBJ_MOVING)
        return JawStatus(moving=moving, object_held=gOBJ == G_OBJ_CONTACT_CLOSING,
                         width_m=self.position_to_width(gPO), reason=_OBJ_REASON[gOBJ])
