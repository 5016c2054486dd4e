"""Hostile configs are refused, each problem named by file and key path, in well under a
second, never with a traceback: NaN/inf anywhere, values that switch a safeguard off,
joint limits beyond the datasheet, a workspace out of reach, unknown driver options,
bad weights, unreadable files and YAML bombs (issue 10, items 2, 3 and 4)."""

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from cell.config import ConfigError, load_system
from hal.arms.elite import EliteArm
from hal.options import InvalidOptions
from motion.datasheets import GENERIC, bounds_for, reach_sphere
from perception.errors import InvalidInput
from perception.nn.train import load_config
from perception.safe_yaml import MAX_NODES, YamlRefused, load_yaml_file, load_yaml_text
from simulators.arm_twin import SimArm
from tests.conftest import CONFIGS, REPO

NAN, INF = float("nan"), float("inf")
ROBOT, CAMERA, GRIPPER = "robots/elite_ec66.yaml", "cameras/ainstec_pro_l_200.yaml", "grippers/dh_ag95.yaml"


def _edit(path: Path, fn) -> None:
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data))


def _set(*keys_and_value):
    """An edit that sets data[k1][k2]... = value."""
    *keys, value = keys_and_value

    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return edit


def _problems(path: Path) -> dict[str, str]:
    """path → file of every problem load_system reports (ConfigError expected)."""
    with pytest.raises(ConfigError) as exc:
        load_system(path)
    return {p.path: p.file for p in exc.value.problems}


def _bomb() -> str:
    """The ~500-byte "billion laughs": nine levels of ten aliases, 10⁹ nodes expanded."""
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"a{i}: &a{i} [{','.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]
    return "\n".join(lines) + "\n"


# (id, file edited relative to configs/, the edit, the key path that must be named,
#  the file the problem must be reported in)
HOSTILE = [
    ("nan_R", "system1.yaml", lambda d: d["camera"]["T_base_cam"]["R"][0].__setitem__(0, NAN),
     "camera.T_base_cam.R[0][0]", "system1.yaml"),
    ("nan_T", "system1.yaml", lambda d: d["camera"]["T_base_cam"]["T"].__setitem__(2, NAN),
     "camera.T_base_cam.T[2]", "system1.yaml"),
    ("nan_cx", CAMERA, _set("intrinsics", "cx", NAN), "camera.intrinsics.cx", CAMERA),
    ("cx_outside_image", CAMERA, _set("intrinsics", "cx", 5000.0), "camera.intrinsics.cx", CAMERA),
    ("nan_c_theta", "system1.yaml", _set("perception", "c_theta", NAN), "perception.c_theta",
     "system1.yaml"),
    ("nan_yaw", "system1.yaml", _set("place", "yaw_rad", NAN), "place.yaw_rad", "system1.yaml"),
    ("inf_workspace", "system1.yaml", lambda d: d["workspace"]["max"].__setitem__(0, INF),
     "workspace.max[0]", "system1.yaml"),
    ("minus_inf_workspace", "system1.yaml", lambda d: d["workspace"]["min"].__setitem__(2, -INF),
     "workspace.min[2]", "system1.yaml"),
    ("inf_move_timeout", "system1.yaml", _set("cell", "move_timeout_s", INF),
     "cell.move_timeout_s", "system1.yaml"),
    ("hour_move_timeout", "system1.yaml", _set("cell", "move_timeout_s", 3600.0),
     "cell.move_timeout_s", "system1.yaml"),
    ("inf_driver_timeout", "system1.yaml", _set("robot", "options", "timeout_s", INF),
     "robot.options.timeout_s", "system1.yaml"),
    ("nan_driver_timeout", "system1.yaml", _set("robot", "options", "timeout_s", NAN),
     "robot.options.timeout_s", "system1.yaml"),
    ("minute_plus_gripper_timeout", "system1.yaml", _set("gripper", "options", "timeout_s", 61.0),
     "gripper.options.timeout_s", "system1.yaml"),
    ("joint_range_1000_rad", ROBOT, lambda d: d["limits"]["position_upper"].__setitem__(0, 1000.0),
     "robot.limits.position_upper[0]", ROBOT),
    ("joint_range_minus_1000_rad", ROBOT,
     lambda d: d["limits"]["position_lower"].__setitem__(1, -1000.0),
     "robot.limits.position_lower[1]", ROBOT),
    ("joint_speed_1000_rad_s", ROBOT, lambda d: d["limits"]["velocity"].__setitem__(0, 1000.0),
     "robot.limits.velocity[0]", ROBOT),
    ("joint_speed_above_datasheet", ROBOT, lambda d: d["limits"]["velocity"].__setitem__(5, 6.0),
     "robot.limits.velocity[5]", ROBOT),
    ("joint_accel_1e6", ROBOT, lambda d: d["limits"]["acceleration"].__setitem__(2, 1e6),
     "robot.limits.acceleration[2]", ROBOT),
    ("bin_min_above_bin_max", "system1.yaml", _set("place", "bin_min", [0.5, -0.55, -0.05]),
     "place", "system1.yaml"),
    ("workspace_out_of_reach", "system1.yaml", _set("workspace", "max", [2.5, 0.40, 0.55]),
     "workspace", "system1.yaml"),
    ("zero_voxel", "system1.yaml", _set("perception", "voxel_size_m", 0.0),
     "perception.voxel_size_m", "system1.yaml"),
    ("zero_height_ref", "system1.yaml", _set("perception", "height_ref_m", 0.0),
     "perception.height_ref_m", "system1.yaml"),
    ("veil_angle_90", "system1.yaml", _set("perception", "veil_angle_deg", 90.0),
     "perception.veil_angle_deg", "system1.yaml"),
    ("unknown_option_key", "system1.yaml", _set("robot", "options", {"hots": "192.168.1.200"}),
     "robot.options.hots", "system1.yaml"),
    ("unknown_gripper_option", "system1.yaml", _set("gripper", "options", "bauds", 9600),
     "gripper.options.bauds", "system1.yaml"),
    ("unknown_driver_default", ROBOT, _set("driver_defaults", "monitr_port", 8056),
     "robot.driver_defaults.monitr_port", ROBOT),
    ("inf_lift_height", "system1.yaml", _set("motion", "lift_height_m", INF),
     "motion.lift_height_m", "system1.yaml"),
    ("lift_height_3_m", "system1.yaml", _set("motion", "lift_height_m", 3.0),
     "motion.lift_height_m", "system1.yaml"),
    ("fast_tcp", "system1.yaml", _set("motion", "linear_speed_m_s", 5.0),
     "motion.linear_speed_m_s", "system1.yaml"),
    ("megabyte_name", "system1.yaml", _set("name", "x" * 1_000_000), "name", "system1.yaml"),
    ("model_outside_its_folder", "system1.yaml", _set("robot", "model", "../robots/elite_ec66"),
     "robot.model", "system1.yaml"),
    ("gripper_min_width_above_opening", GRIPPER, _set("min_width_m", 0.2), "gripper", GRIPPER),
    ("huge_resolution", CAMERA, _set("resolution", "width", 10 ** 9), "camera.resolution.width",
     CAMERA),
    ("depth_range_inf", CAMERA, _set("depth_range_m", [0.45, INF]), "camera.depth_range_m[1]",
     CAMERA),
]


@pytest.mark.parametrize("case, file, edit, key, where", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_value_is_named_by_key_path(config_copy, case, file, edit, key, where):
    _edit(config_copy / file, edit)
    t0 = time.perf_counter()
    problems = _problems(config_copy / "system1.yaml")
    assert time.perf_counter() - t0 < 1.0
    assert key in problems, problems
    assert problems[key].endswith(where)


@pytest.mark.parametrize("content, found", [(b"", "an empty file"),
                                            (b"these are not weights\n", "text?")])
def test_empty_or_text_checkpoint_is_refused_at_perception_checkpoint(config_copy, content, found):
    (config_copy / "bad.pt").write_bytes(content)
    _edit(config_copy / "system1.yaml", _set("perception", "checkpoint", "bad.pt"))
    with pytest.raises(ConfigError) as exc:
        load_system(config_copy / "system1.yaml")
    (problem,) = exc.value.problems
    assert problem.path == "perception.checkpoint" and found in problem.found


def test_checkpoint_of_another_form_is_refused(config_copy):
    import torch

    torch.save({"format": "cdrgp-policynet-v1", "config": {"no_such_argument": 1},
                "state_dict": {}, "extra": {}}, config_copy / "other.pt")
    _edit(config_copy / "system1.yaml", _set("perception", "checkpoint", "other.pt"))
    with pytest.raises(ConfigError) as exc:
        load_system(config_copy / "system1.yaml")
    (problem,) = exc.value.problems
    assert problem.path == "perception.checkpoint" and "not a PolicyNet's" in problem.found


def test_shipped_weights_load_at_validate_time_well_under_a_second():
    import cell.config as config
    from perception.nn import load_checkpoint

    weights = REPO / "models" / "boxes" / "policy.pt"
    load_checkpoint(weights)  # torch imported and warm: time the load itself
    st = weights.stat()
    config._checkpoint_load_error.cache_clear()
    t0 = time.perf_counter()
    assert config._checkpoint_load_error(str(weights), st.st_mtime_ns, st.st_size) is None
    assert time.perf_counter() - t0 < 0.5  # 0.15 s measured here (3.3 MB, CPU)


# ---------------------------------------------------------------- files that are not YAML
def _unreadable(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / "system.yaml"
    if kind == "directory":
        path.mkdir()
    elif kind == "binary":
        path.write_bytes(bytes(range(256)) * 4)
    elif kind == "fifo":
        os.mkfifo(path)  # nobody writes: a blocking open would hang for ever
    elif kind == "alias_bomb":
        path.write_text(_bomb())
    elif kind == "five_mb_list":
        path.write_text("name: [" + ",".join(["0"] * 2_500_000) + "]\n")
    elif kind == "nodes_under_size_cap":
        path.write_text("name: [" + ",".join(["0"] * (MAX_NODES + 10)) + "]\n")
    elif kind == "cyclic_alias":
        path.write_text("name: &a [1, *a]\n")
    elif kind == "deep_nesting":
        path.write_text("name: " + "[" * 10_000 + "]" * 10_000 + "\n")
    return path


UNREADABLE = {"directory": "a directory", "binary": "UTF-8", "fifo": "FIFO",
              "alias_bomb": "nodes", "five_mb_list": "at most 1048576 bytes",
              "nodes_under_size_cap": "nodes", "cyclic_alias": "cyclic",
              "deep_nesting": "nest"}


@pytest.mark.parametrize("kind", UNREADABLE)
def test_unreadable_or_bomb_file_is_a_problem_within_a_second(tmp_path, kind):
    path = _unreadable(tmp_path, kind)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as exc:
        load_system(path)
    assert time.perf_counter() - t0 < 1.0
    (problem,) = exc.value.problems
    assert problem.file == str(path) and UNREADABLE[kind] in str(problem)


def test_unreadable_model_file_is_named(config_copy):
    (config_copy / ROBOT).unlink()
    (config_copy / ROBOT).mkdir()
    problems = _problems(config_copy / "system1.yaml")
    assert problems[""].endswith(ROBOT)


def test_permission_denied_is_a_reason_not_a_traceback(tmp_path, monkeypatch):
    # Root reads any file, so a chmod cannot show it here: the open itself is refused.
    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "open", denied)
    with pytest.raises(YamlRefused, match="permission denied"):
        load_yaml_file(tmp_path / "system.yaml")


def test_bounded_loader_keeps_anchors_that_expand_little():
    assert load_yaml_text("a: &x [1, 2]\nb: *x\n") == {"a": [1, 2], "b": [1, 2]}


def test_training_config_goes_through_the_bounded_loader(tmp_path):
    (tmp_path / "train.yaml").write_text(_bomb())
    with pytest.raises(InvalidInput, match="nodes"):
        load_config(tmp_path / "train.yaml")


# ---------------------------------------------------------------- the command line
def _cli(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cell.cli", *args], capture_output=True,
                          text=True, cwd=REPO, timeout=60)
    return proc, time.perf_counter() - t0


@pytest.mark.parametrize("case", ["nan_R", "inf_driver_timeout", "unknown_option_key",
                                  "joint_speed_1000_rad_s", "megabyte_name"])
@pytest.mark.parametrize("command", [["validate"], ["run", "--sim"]])
def test_cli_refuses_hostile_values_with_exit_2(config_copy, tmp_path, case, command):
    _, file, edit, key, _ = next(h for h in HOSTILE if h[0] == case)
    _edit(config_copy / file, edit)
    out = ["--out", str(tmp_path / "run")] if command[0] == "run" else []
    proc, wall_s = _cli(command[0], "--config", str(config_copy / "system1.yaml"), *command[1:], *out)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert re.search(rf": {re.escape(key)}: expected .*, found ", proc.stdout)
    assert "Traceback" not in proc.stdout + proc.stderr
    assert wall_s < 3.0  # ~0.6 s here: interpreter, imports and the check (slack for load)


@pytest.mark.parametrize("kind", ["directory", "binary", "alias_bomb", "five_mb_list", "fifo"])
def test_cli_refuses_unreadable_files_with_exit_2(tmp_path, kind):
    path = _unreadable(tmp_path, kind)
    proc, wall_s = _cli("validate", "--config", str(path))
    assert proc.returncode == 2 and UNREADABLE[kind] in proc.stdout
    assert "Traceback" not in proc.stdout + proc.stderr
    assert wall_s < 3.0


# ---------------------------------------------------------------- the pieces behind the checks
def test_datasheet_table_and_generic_bounds():
    assert bounds_for("dobot_cr5").velocity_rad_s == (math.radians(180),) * 6
    assert bounds_for("some_new_arm") is GENERIC
    # An arm model of its own is checked against the generic physical bounds.
    centre, radius = reach_sphere([[0, 0, 0.1], [0, 0, 0], [0.4, 0, 0], [0.3, 0, 0.1],
                                   [0, 0.1, 0], [0, 0.1, 0]], [0, 0, 0.15])
    assert centre.tolist() == [0, 0, 0.1]
    assert radius == pytest.approx(0.4 + math.hypot(0.3, 0.1) + 0.1 + 0.1 + 0.15)


def test_unknown_model_gets_the_generic_bounds(config_copy):
    text = (config_copy / ROBOT).read_text().replace("model: elite_ec66", "model: my_arm")
    (config_copy / "robots" / "my_arm.yaml").write_text(text)
    _edit(config_copy / "system1.yaml", _set("robot", "model", "my_arm"))
    load_system(config_copy / "system1.yaml")  # the EC66's limits are within the generic ones
    _edit(config_copy / "robots" / "my_arm.yaml",
          lambda d: d["limits"]["velocity"].__setitem__(0, 20.0))
    problems = _problems(config_copy / "system1.yaml")
    assert set(problems) == {"robot.limits.velocity[0]"}


def test_unknown_driver_still_validates_and_third_party_options_stay_free(config_copy):
    _edit(config_copy / "system1.yaml", _set("robot", "driver", "kuka"))
    _edit(config_copy / "system1.yaml", _set("robot", "options", {"anything": [1, 2]}))
    assert load_system(config_copy / "system1.yaml").system.robot.driver == "kuka"


def test_drivers_parse_their_options_with_the_same_schema():
    cfg = load_system(CONFIGS / "system1.yaml")
    from cell.wiring import build_devices

    devices = build_devices(cfg, sim=False, scenario=1, seed=0, speed_factor=1.0)
    assert (devices.arm.host, devices.arm.timeout_s) == ("192.168.1.200", 2.0)
    with pytest.raises(InvalidOptions) as exc:
        EliteArm(devices.model, devices.safety, {"hots": "x", "timeout_s": INF}, None)
    assert "options.hots" in str(exc.value) and "options.timeout_s" in str(exc.value)
    # The twin stands in for the real driver and takes its options as they are.
    twin = SimArm(devices.model, devices.safety, {"host": "192.168.1.200", "monitor_port": 8056},
                  devices.sim)
    assert twin.options["monitor_port"] == 8056
