"""ToolIOGripper: switches the arm's tool outputs, reads its caught input, states widths."""

from __future__ import annotations

import math
import time

import pytest

from hal.base import ToolIO
from hal.errors import DeviceError, DeviceTimeout, PreshapeUnsupported
from hal.grippers.tool_io import ToolIOGripper
from hal.registry import driver_class
from hal.specs import GripperSpec

SPEC = GripperSpec(model="pneumatic", max_opening_m=0.06, close_time_s=0.02)


class FlangeIO:
    """Stand-in for an arm's tool flange I/O (hal.base.ToolIO): records every output
    write, serves inputs from a dict; an unknown line is an error, as on the controller."""

    def __init__(self, n_outputs: int = 2, inputs: dict[int, bool] | None = None) -> None:
        self.outputs = {i: False for i in range(1, n_outputs + 1)}
        self.inputs = dict(inputs or {})
        self.writes: list[tuple[int, bool, float]] = []

    def set_tool_output(self, index: int, on: bool, timeout_s: float = 1.0) -> None:
        if index not in self.outputs:
            raise DeviceError(f"no tool output {index}")
        self.outputs[index] = on
        self.writes.append((index, on, timeout_s))

    def get_tool_input(self, index: int, timeout_s: float = 1.0) -> bool:
        if index not in self.inputs:
            raise DeviceError(f"no tool input {index}")
        return self.inputs[index]


def gripper(arm: FlangeIO, **options) -> ToolIOGripper:
    g = ToolIOGripper(SPEC, options, None, arm=arm)
    g.connect()
    return g


def test_registered_as_tool_io_and_the_double_is_a_tool_io():
    assert driver_class("gripper", "tool_io") is ToolIOGripper
    assert isinstance(FlangeIO(), ToolIO)


@pytest.mark.parametrize("arm", [None, object()])
def test_an_arm_without_tool_io_is_refused(arm):
    with pytest.raises(DeviceError, match="tool I/O"):
        ToolIOGripper(SPEC, {}, None, arm=arm)


def test_single_valve_without_caught_input_assumes_held():
    arm = FlangeIO()
    g = gripper(arm, io_timeout_s=0.3)
    result = g.close_jaws()
    assert arm.writes == [(1, True, 0.3)]
    assert result.caught and math.isnan(result.width_m) and math.isnan(g.width_m())
    g.open()
    assert arm.writes[-1] == (1, False, 0.3)
    assert g.width_m() == SPEC.max_opening_m


def test_double_acting_inverted_valves():
    arm = FlangeIO(n_outputs=2)
    g = gripper(arm, close_output=2, open_output=1, invert=True)
    g.close_jaws()
    # the open valve is released first, then the close valve is driven (active low)
    assert [(i, on) for i, on, _ in arm.writes] == [(1, True), (2, False)]
    arm.writes.clear()
    g.open()
    assert [(i, on) for i, on, _ in arm.writes] == [(2, True), (1, False)]


def test_caught_input_decides_caught_and_width():
    arm = FlangeIO(inputs={3: False})
    g = gripper(arm, caught_input=3)
    miss = g.close_jaws()
    assert not miss.caught and miss.width_m == 0.0 and "nothing" in g.last_reason
    g.open()
    arm.inputs[3] = True
    hit = g.close_jaws()
    assert hit.caught and math.isnan(hit.width_m)
    arm.inputs[3] = False  # the part slid out while lifting
    assert g.width_m() < SPEC.min_width_m


def test_settle_time_is_waited_and_a_short_timeout_refused_before_switching():
    arm = FlangeIO()
    g = gripper(arm, settle_s=0.05)
    t0 = time.monotonic()
    g.close_jaws(timeout_s=1.0)
    assert time.monotonic() - t0 >= 0.05
    arm.writes.clear()
    with pytest.raises(DeviceTimeout, match="settle_s"):
        g.open(timeout_s=0.01)
    assert arm.writes == []


def test_a_missing_caught_input_fails_at_connect():
    g = ToolIOGripper(SPEC, {"caught_input": 7}, None, arm=FlangeIO())
    with pytest.raises(DeviceError, match="no tool input 7"):
        g.connect()
    assert not g.is_connected


def test_binary_jaws_cannot_be_preshaped():
    arm = FlangeIO()
    g = gripper(arm)
    assert not g.can_preshape
    with pytest.raises(PreshapeUnsupported, match="cannot pre-shape"):
        g.preshape(0.03)
    assert arm.writes == []  # nothing switched
