"""AiNSTEC driver: vendor SDK loaded by name; against the fake SDK talking to the loopback
frame server that owns the camera twin."""

import dataclasses

import numpy as np
import pytest

from cell.config import load_system
from cell.wiring import T_base_cam_of, camera_spec_of
from hal.base import CameraIntrinsics
from hal.cameras.ainstec import AinstecCamera, capture_to_frame
from hal.errors import ConnectionLost, DeviceError, DeviceFault, DeviceTimeout, ProtocolError
from simulators.camera_twin import SimCamera
from simulators.context import SimContext
from simulators.emulators.ainstec_sdk import Capture
from simulators.emulators.camera_server import CameraServer
from simulators.scenarios import make_world
from tests.conftest import CONFIGS

FAKE_SDK = "simulators.emulators.ainstec_sdk"


@pytest.fixture(scope="module")
def system1():
    return load_system(CONFIGS / "system1.yaml")


def make_twin(system1, spec, sim):
    return SimCamera(spec, T_base_cam_of(system1), {"serial": "AIN-0042"}, sim)


@pytest.fixture
def rig(system1):
    """A camera server owning the AiNSTEC twin (at 1/8 resolution) on an ephemeral port,
    and the twin's spec and simulation to render the same frame again."""
    spec = dataclasses.replace(camera_spec_of(system1),
                               intrinsics=CameraIntrinsics(203, 155, 218.75, 218.75, 101.0, 77.0))
    sim = SimContext(world=make_world(1, 0), speed_factor=float("inf"), seed=5)
    server = CameraServer(make_twin(system1, spec, sim), port=0).start()
    yield server, spec, sim
    server.stop()


def driver(system1, spec, server, **options):
    return AinstecCamera(spec, T_base_cam_of(system1),
                         {"serial": "", "sdk_module": FAKE_SDK,
                          "sdk_options": {"host": "127.0.0.1", "port": server.address[1]}, **options},
                         None)


def test_missing_sdk_module_says_which_and_how(system1):
    cam = AinstecCamera(camera_spec_of(system1), T_base_cam_of(system1),
                        {"sdk_module": "no_such_ainstec_vendor_sdk"}, None)
    with pytest.raises(DeviceError, match="'no_such_ainstec_vendor_sdk' is not installed.*sdk_module"):
        cam.connect()
    default = AinstecCamera(camera_spec_of(system1), T_base_cam_of(system1), {}, None)
    with pytest.raises(DeviceError, match="'ainstec_sdk' is not installed"):
        default.connect()
    not_an_sdk = AinstecCamera(camera_spec_of(system1), T_base_cam_of(system1), {"sdk_module": "json"}, None)
    with pytest.raises(DeviceError, match="lacks list_devices\\(\\), open\\(\\)"):
        not_an_sdk.connect()


def test_driver_captures_the_twin_through_the_fake_sdk(system1, rig):
    server, spec, sim = rig
    sim.advance(2.5)
    cam = driver(system1, spec, server)
    cam.connect()
    assert cam.serial == "AIN-0042"
    got = cam.capture(timeout_s=5.0)
    want = make_twin(system1, spec, sim)  # same seed and capture number: the same frame
    want.connect()
    want = want.capture()
    assert got.intrinsics == spec.intrinsics
    assert got.depth_m.dtype == np.float32
    assert np.array_equal(got.depth_m > 0, want.depth_m > 0)
    assert np.allclose(got.depth_m, want.depth_m, rtol=1e-6, atol=0)  # mm on the wire
    assert np.array_equal(got.color, want.color)
    assert got.stamp_s == 2.5
    assert np.array_equal(got.T_base_cam, T_base_cam_of(system1))
    assert server.n_triggers == 1
    cam.close()


def test_driver_at_full_resolution(system1):
    spec = camera_spec_of(system1)
    sim = SimContext(world=make_world(1, 0), speed_factor=float("inf"), seed=0)
    with CameraServer(make_twin(system1, spec, sim), port=0) as server:
        cam = driver(system1, spec, server)
        cam.connect()
        frame = cam.capture(timeout_s=10.0)
        cam.close()
    assert frame.depth_m.shape == (1240, 1624) and frame.color.shape == (1240, 1624, 3)
    assert 0.45 <= np.median(frame.depth_m[frame.depth_m > 0]) <= 1.6


def test_serial_selection(system1, rig):
    server, spec, _ = rig
    cam = driver(system1, spec, server, serial="AIN-9999")
    with pytest.raises(DeviceError, match="serial 'AIN-9999' not found; found: AIN-0042"):
        cam.connect()
    named = driver(system1, spec, server, serial="AIN-0042")
    named.connect()
    assert named.capture(timeout_s=5.0).serial == "AIN-0042"
    named.close()


def test_bad_server_reply_is_a_protocol_error(system1, rig):
    server, spec, _ = rig
    cam = driver(system1, spec, server)
    cam.connect()
    server.garbage = True
    with pytest.raises(ProtocolError, match="bad answer from the camera.*expected magic"):
        cam.capture(timeout_s=2.0)
    server.garbage = False
    with pytest.raises(ConnectionLost):  # the stream is out of step: the SDK dropped it
        cam.capture(timeout_s=2.0)
    cam.close()


def test_camera_error_code_and_timeout(system1, rig):
    server, spec, _ = rig
    cam = driver(system1, spec, server)
    cam.connect()
    server.error_code = 1207
    with pytest.raises(DeviceFault, match="camera error 1207") as info:
        cam.capture(timeout_s=2.0)
    assert info.value.code == 1207
    server.error_code = None
    server.delay_s = 1.0
    with pytest.raises(DeviceTimeout, match="trigger timed out"):
        cam.capture(timeout_s=0.2)
    cam.close()


def test_malformed_sdk_captures_are_protocol_errors():
    good = dict(depth_mm=np.full((4, 5), 800, np.uint16), color=None, fx=5.0, fy=5.0, cx=2.0,
                cy=1.5, timestamp_s=1.0)
    frame = capture_to_frame(Capture(**good), np.eye(4), "s")
    assert frame.depth_m[0, 0] == pytest.approx(0.8) and frame.intrinsics.width_px == 5
    for bad, match in [({"depth_mm": np.zeros((4, 5), np.int32)}, "uint16 or float"),
                       ({"depth_mm": np.zeros(20, np.float32)}, "uint16 or float"),
                       ({"fx": -1.0}, "intrinsics invalid"),
                       ({"color": np.zeros((4, 4, 3), np.uint8)}, "colour must be 4×5×3"),
                       ({"depth_mm": np.full((4, 5), -3.0, np.float32)}, "negative")]:
        with pytest.raises(ProtocolError, match=match):
            capture_to_frame(Capture(**{**good, **bad}), np.eye(4), "s")
