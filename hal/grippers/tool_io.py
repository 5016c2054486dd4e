"""A gripper wired to the arm's tool flange I/O (pneumatic valve or simple electric jaw).

The arm driver implements hal.base.ToolIO (Elite / Dobot tool digital outputs and inputs);
this driver only switches those lines:
  close_output (index, default 1): on while closed;
  open_output (optional index): a second valve, on while open (double-acting cylinders);
  invert (default false): the outputs are active low (off = active);
  caught_input (optional index): a digital input that is on while an object is held
    (a part-present or end-of-stroke sensor);
  settle_s (default spec.close_time_s): the jaws' travel time, waited after switching,
    since nothing reports the end of the motion;
  io_timeout_s (default 1.0): timeout of each tool I/O call on the arm.

The valves only open or shut: the jaws cannot be pre-shaped to a given opening
(`can_preshape` is False, so the cell plans no rim grasps for it).

There is no position feedback, so widths are stated, not measured: width_m() returns
max_opening_m after open(); after close_jaws() it returns 0.0 when the caught input says
nothing is held, and NaN (width unknown) when something is held or no caught input is
configured. Without a caught input close_jaws() cannot see a miss and reports caught=True.
NaN compares false, so the cell's "width below min_width_m → slipped" check only fires
with a caught input.
"""

from __future__ import annotations

import math
import time
from typing import Annotated

from pydantic import Field

from hal.base import GripResult, Gripper, ToolIO
from hal.errors import DeviceError, DeviceTimeout
from hal.options import DriverOptions, TimeoutS, parse_options
from hal.registry import register
from hal.specs import GripperSpec


# A tool flange has a handful of digital lines; an index beyond this is a typo.
_LineIndex = Annotated[int, Field(ge=0, le=63)]


@register("gripper", "tool_io")
class ToolIOGripper(Gripper):
    class Options(DriverOptions):
        close_output: _LineIndex = 1
        open_output: _LineIndex | None = None
        invert: bool = False
        caught_input: _LineIndex | None = None
        settle_s: Annotated[float, Field(ge=0, le=10.0)] | None = None  # None: close_time_s
        io_timeout_s: TimeoutS = 1.0

    def __init__(self, spec: GripperSpec, options: dict, sim=None, arm=None) -> None:
        super().__init__()
        if not isinstance(arm, ToolIO):
            raise DeviceError(
                f"the tool_io gripper needs an arm driver with tool I/O (hal.base.ToolIO: "
                f"set_tool_output / get_tool_input); got {type(arm).__name__}")
        self.spec = spec
        self.arm = arm
        opts = parse_options(self.Options, options, "tool_io gripper")
        self.close_output = opts.close_output
        self.open_output = opts.open_output
        self.invert = opts.invert
        self.caught_input = opts.caught_input
        self.settle_s = spec.close_time_s if opts.settle_s is None else opts.settle_s
        self.io_timeout_s = opts.io_timeout_s
        self.last_reason = ""
        self._width_m = spec.max_opening_m

    @property
    def max_opening_m(self) -> float:
        return self.spec.max_opening_m

    def _connect(self, timeout_s: float) -> None:
        """The lines belong to the arm, which is connected first; a configured caught
        input is read once so a wrong index fails here rather than mid-cycle."""
        if self.caught_input is not None:
            self.arm.get_tool_input(self.caught_input, timeout_s=min(timeout_s, self.io_timeout_s))

    def _close(self) -> None:
        """Nothing to release: the outputs keep their state (a held object stays held)."""

    def open(self, timeout_s: float = 3.0) -> None:
        self._require_connected()
        self._drive(closing=False, timeout_s=timeout_s)
        self._width_m = self.spec.max_opening_m
        self.last_reason = "opened"

    def close_jaws(self, timeout_s: float = 3.0) -> GripResult:
        self._require_connected()
        self._drive(closing=True, timeout_s=timeout_s)
        if self.caught_input is None:
            self._width_m = math.nan
            self.last_reason = "closed; no caught input, assumed held"
            return GripResult(caught=True, width_m=self._width_m)
        caught = self._held()
        self.last_reason = "object held (caught input on)" if caught else (
            "caught input off: nothing between the jaws")
        return GripResult(caught=caught, width_m=self._width_m)

    def width_m(self) -> float:
        """See the module docstring: stated, not measured; re-reads the caught input."""
        self._require_connected()
        if self.caught_input is not None and not math.isclose(self._width_m, self.max_opening_m):
            self._held()
        return self._width_m

    def _held(self) -> bool:
        held = self.arm.get_tool_input(self.caught_input, timeout_s=self.io_timeout_s)
        self._width_m = math.nan if held else 0.0
        return held

    def _drive(self, closing: bool, timeout_s: float) -> None:
        """Switch the valves and wait settle_s; refused up front (nothing switched) when
        settle_s exceeds the timeout, since nothing could confirm the motion in time."""
        if self.settle_s > timeout_s:
            raise DeviceTimeout(f"jaws need settle_s = {self.settle_s:.3f} s, "
                                f"timeout {timeout_s:.3f} s")
        if self.open_output is not None and closing:  # release the opposite valve first
            self._set(self.open_output, False)
        self._set(self.close_output, closing)
        if self.open_output is not None and not closing:
            self._set(self.open_output, True)
        time.sleep(self.settle_s)

    def _set(self, index: int, active: bool) -> None:
        self.arm.set_tool_output(index, active != self.invert, timeout_s=self.io_timeout_s)
