"""Robotiq 2F-85 and DH AG-95 drivers against the Modbus RTU emulator on a pty pair."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from cell.config import load_system
from cell.place import tool_down_pose
from cell.wiring import gripper_spec_of
from hal.errors import ConnectionLost, DeviceFault, DeviceTimeout, ProtocolError
from hal.grippers.dh import DHGripper
from hal.grippers.robotiq import RobotiqGripper
from hal.registry import driver_class
from simulators.context import SimContext
from simulators.emulators.modbus_gripper import ModbusGripperEmulator
from simulators.gripper_twin import SimGripper, surface_centroid
from simulators.scenarios import make_world

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# vendor → (driver, system file whose gripper it is)
VENDORS = {"robotiq": (RobotiqGripper, "system2.yaml"), "dh": (DHGripper, "system1.yaml")}
TIMEOUT_S = 0.2  # per Modbus request
TARGET_ID = 1  # block_50x25x25 of scenario 1, seed 0


def spec_of(vendor: str):
    return gripper_spec_of(load_system(CONFIGS / VENDORS[vendor][1]))


def driver(vendor: str, emu: ModbusGripperEmulator, **options):
    cls = VENDORS[vendor][0]
    opts = {"port": emu.port_path, "unit": emu.unit, "timeout_s": TIMEOUT_S, **options}
    return cls(spec_of(vendor), opts, None)


def twin_cell(vendor: str) -> tuple[SimGripper, SimContext]:
    sim = SimContext(make_world(1, 0), speed_factor=float("inf"))
    return SimGripper(spec_of(vendor), {}, sim), sim


def pose_at_target(sim: SimContext, spec, dz: float = 0.0) -> np.ndarray:
    """Top-down TCP on the target block, jaws across its 25 mm side, tips 3 mm above
    the table."""
    obj = sim.world.get(TARGET_ID)
    c = surface_centroid(obj)
    R = obj.T_base_obj[:3, :3]
    yaw = np.arctan2(R[1, 1], R[0, 1])  # the block's y axis (25 mm)
    z = sim.world.table_height_at(c[0], c[1]) + spec.finger_depth_m / 2 + 0.003 + dz
    return tool_down_pose(np.array([c[0], c[1], z]), yaw)


@pytest.fixture(params=sorted(VENDORS))
def vendor(request) -> str:
    return request.param


@pytest.fixture
def standalone(vendor):
    with ModbusGripperEmulator(vendor, max_opening_m=spec_of(vendor).max_opening_m) as emu:
        yield emu


@pytest.fixture
def twin_rig(vendor):
    """Emulator driven by a gripper twin on a scenario-1 world, and the connected driver."""
    twin, sim = twin_cell(vendor)
    with ModbusGripperEmulator(vendor, twin=twin) as emu:
        gripper = driver(vendor, emu)
        gripper.connect(timeout_s=2.0)
        yield gripper, sim, emu
        gripper.close()


def test_drivers_are_registered_under_their_config_names():
    assert driver_class("gripper", "robotiq_modbus") is RobotiqGripper
    assert driver_class("gripper", "dh_modbus") is DHGripper


def test_robotiq_frames_are_the_manuals():
    """Activation, close and open at full speed and force, byte for byte as in the 2F-85
    manual's Modbus RTU examples (unit 9)."""
    with ModbusGripperEmulator("robotiq", max_opening_m=0.085) as emu:
        g = driver("robotiq", emu)
        g.connect(timeout_s=2.0)
        assert emu.frames_received[0].hex(" ") == "09 10 03 e8 00 03 06 00 00 00 00 00 00 73 30"
        assert emu.frames_received[1].hex(" ") == "09 10 03 e8 00 03 06 01 00 00 00 00 00 72 e1"
        assert emu.frames_received[2].hex(" ") == "09 03 07 d0 00 03 04 0e"  # status read
        n = len(emu.frames_received)
        g.close_jaws()
        assert emu.frames_received[n].hex(" ") == "09 10 03 e8 00 03 06 09 00 00 ff ff ff 42 29"
        n = len(emu.frames_received)
        g.open()
        assert emu.frames_received[n].hex(" ") == "09 10 03 e8 00 03 06 09 00 00 00 ff ff 72 19"
        g.close()


def test_dh_frames_are_the_manuals():
    """Initialisation, its state read and "set 50 % speed" as in the DH manual (unit 1)."""
    with ModbusGripperEmulator("dh", max_opening_m=0.095) as emu:
        g = driver("dh", emu, speed_pct=50)
        g.connect(timeout_s=2.0)
        frames = [f.hex(" ") for f in emu.frames_received]
        assert frames[0] == "01 06 01 00 00 01 49 f6"
        assert frames[1] == "01 03 02 00 00 01 85 b2"
        assert "01 06 01 04 00 32 48 22" in frames
        n = len(emu.frames_received)
        g.close_jaws()
        assert emu.frames_received[n].hex(" ") == "01 06 01 03 00 00 78 36"  # position 0 ‰
        g.close()


def test_activate_then_open_reads_the_max_opening(vendor, standalone):
    g = driver(vendor, standalone)
    g.connect(timeout_s=2.0)
    g.close_jaws()
    assert g.width_m() == pytest.approx(0.0, abs=1e-9)
    g.open()
    assert g.width_m() == pytest.approx(g.max_opening_m, abs=1e-9)
    g.close()


COUNT_M = {"robotiq": 0.085 / 255, "dh": 0.095 / 1000}  # one position count


def test_preshape_reaches_the_width_and_refuses_a_bad_one(vendor, standalone):
    """Any position request is a target (Robotiq rPR 0-255, DH 0-1000 per mille): half the
    stroke is rPR 128 / 500 per mille, from open or from closed; widths outside
    (0, max_opening_m] are refused before anything is sent."""
    g = driver(vendor, standalone)
    g.connect(timeout_s=2.0)
    assert g.can_preshape
    width = 0.5 * g.max_opening_m
    for start in (g.open, g.close_jaws):
        start()
        n = len(standalone.frames_received)
        g.preshape(width, timeout_s=2.0)
        request = standalone.frames_received[n]
        if vendor == "robotiq":  # FC16 from 0x03E8: rPR is the low byte of the 2nd register
            assert request[:7].hex(" ") == "09 10 03 e8 00 03 06" and request[10] == 128
        else:  # FC06 to 0x0103
            assert request[:6].hex(" ") == "01 06 01 03 01 f4"
        assert g.width_m() == pytest.approx(width, abs=COUNT_M[vendor])
    n = len(standalone.frames_received)
    for bad in (0.0, -0.01, g.max_opening_m + 0.001, float("nan")):
        with pytest.raises(ValueError, match="pre-shape width"):
            g.preshape(bad)
    assert len(standalone.frames_received) == n
    g.close()


def test_preshape_through_the_emulator_moves_the_twin(twin_rig):
    gripper, sim, emu = twin_rig
    gripper.preshape(0.03, timeout_s=2.0)
    assert emu.jaws.twin.width_m() == pytest.approx(0.03, abs=COUNT_M["dh"] + 1e-9)
    assert gripper.width_m() == pytest.approx(0.03, abs=COUNT_M["robotiq"])
    assert sim.held_obj_id is None and not emu.jaws.held


def test_close_on_nothing_is_not_caught(twin_rig):
    gripper, sim, _ = twin_rig
    sim.set_tcp(tool_down_pose(np.array([0.70, 0.30, 0.05]), 0.0))  # empty table corner
    gripper.open()
    assert gripper.width_m() == pytest.approx(gripper.max_opening_m, abs=1e-9)
    result = gripper.close_jaws()
    assert not result.caught and result.width_m == pytest.approx(0.0, abs=1e-9)
    assert "no object" in gripper.last_reason
    assert sim.held_obj_id is None


def test_close_on_an_object_catches_it_at_its_width(twin_rig):
    gripper, sim, _ = twin_rig
    gripper.open()
    sim.set_tcp(pose_at_target(sim, gripper.spec))
    result = gripper.close_jaws()
    assert result.caught, gripper.last_reason
    assert result.width_m == pytest.approx(0.025, abs=0.001)  # the block's 25 mm side
    assert gripper.width_m() == pytest.approx(result.width_m, abs=1e-9)
    assert sim.held_obj_id == TARGET_ID
    gripper.open()  # released (dropped back onto the table: not above the bin)
    assert sim.held_obj_id is None and sim.world.get(TARGET_ID).on_table
    assert gripper.width_m() == pytest.approx(gripper.max_opening_m, abs=1e-9)


def test_an_object_that_slides_out_reads_as_dropped(twin_rig):
    gripper, sim, _ = twin_rig
    sim.world.get(TARGET_ID).slippery = True
    sim.set_tcp(pose_at_target(sim, gripper.spec))
    assert gripper.close_jaws().caught
    sim.set_tcp(pose_at_target(sim, gripper.spec, dz=0.05))  # lift: it slides out
    assert gripper.width_m() < gripper.spec.min_width_m
    assert "dropped" in gripper.last_reason or "lost" in gripper.last_reason


FAULTS = {"robotiq": 0x0E, "dh": 4}  # Robotiq gFLT overcurrent; DH Modbus device failure


def test_vendor_fault_raises_with_its_code_and_latches(vendor, standalone):
    g = driver(vendor, standalone)
    g.connect(timeout_s=2.0)
    standalone.set_fault(FAULTS[vendor])
    with pytest.raises(DeviceFault) as err:
        g.close_jaws()
    assert err.value.code == FAULTS[vendor]
    standalone.set_fault(0)  # the device is fine again, but the driver waits for a reset
    with pytest.raises(DeviceFault, match="clear_fault"):
        g.open()
    g.clear_fault(timeout_s=2.0)
    g.open()
    assert g.width_m() == pytest.approx(g.max_opening_m, abs=1e-9)
    g.close()


def test_robotiq_clear_fault_resets_the_gripper():
    with ModbusGripperEmulator("robotiq", max_opening_m=0.085) as emu:
        g = driver("robotiq", emu)
        g.connect(timeout_s=2.0)
        emu.set_fault(0x0E)
        with pytest.raises(DeviceFault):
            g.width_m()
        g.clear_fault(timeout_s=2.0)  # rACT 0 → 1 clears gFLT on the device
        assert g.close_jaws().width_m == pytest.approx(0.0, abs=1e-9)
        g.close()


def test_dh_clear_fault_fails_while_the_gripper_stays_faulted():
    with ModbusGripperEmulator("dh", max_opening_m=0.095) as emu:
        g = driver("dh", emu)
        g.connect(timeout_s=2.0)
        emu.set_fault(6)
        with pytest.raises(DeviceFault) as err:
            g.clear_fault(timeout_s=1.0)
        assert err.value.code == 6 and "busy" in str(err.value)
        g.close()


def test_no_reply_raises_device_timeout_within_the_timeout(vendor, standalone):
    g = driver(vendor, standalone)
    g.connect(timeout_s=2.0)
    standalone.no_reply = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="no reply"):
        g.close_jaws(timeout_s=1.0)
    assert time.monotonic() - t0 < TIMEOUT_S + 0.3
    standalone.no_reply = False
    g.open()  # the link recovers
    g.close()


def test_corrupt_crc_is_a_protocol_error(vendor, standalone):
    g = driver(vendor, standalone)
    g.connect(timeout_s=2.0)
    standalone.corrupt_crc = True
    t0 = time.monotonic()
    with pytest.raises(ProtocolError, match="CRC"):
        g.width_m()
    assert time.monotonic() - t0 < TIMEOUT_S + 0.3
    standalone.corrupt_crc = False
    assert g.width_m() == pytest.approx(g.max_opening_m, abs=1e-9)
    g.close()


def test_wrong_unit_id_gets_no_reply(vendor, standalone):
    g = driver(vendor, standalone, unit=standalone.unit + 1)
    with pytest.raises(DeviceTimeout):
        g.connect(timeout_s=1.0)
    assert not g.is_connected


def test_motion_slower_than_the_timeout_raises(vendor):
    spec = spec_of(vendor)
    with ModbusGripperEmulator(vendor, max_opening_m=spec.max_opening_m, travel_s=1.0) as emu:
        g = driver(vendor, emu)
        g.connect(timeout_s=3.0)  # activation waits for its travel too
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="still moving"):
            g.close_jaws(timeout_s=0.1)
        assert time.monotonic() - t0 < 0.1 + 0.3
        g.close()


def test_missing_serial_port_is_a_clear_error(vendor):
    g = VENDORS[vendor][0](spec_of(vendor), {"port": "/dev/does-not-exist"}, None)
    with pytest.raises(ConnectionLost, match="/dev/does-not-exist"):
        g.connect(timeout_s=0.5)
    with pytest.raises(ValueError, match="options.port"):
        VENDORS[vendor][0](spec_of(vendor), {}, None)
