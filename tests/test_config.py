import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cell.config import ConfigError, load_system
from tests.conftest import CONFIGS, REPO


def _edit(path: Path, fn) -> None:
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data))


@pytest.mark.parametrize("name", ["system1.yaml", "system2.yaml"])
def test_shipped_systems_validate(name):
    cfg = load_system(CONFIGS / name)
    assert cfg.system.perception.voxel_size_m == 0.005
    assert (cfg.system.perception.n_theta, cfg.system.perception.alpha) == (60, 0.3)
    assert (cfg.system.perception.c_theta, cfg.system.perception.d_theta) == (0.5, 2)


def test_systems_differ_only_in_devices_chosen_by_yaml():
    s1, s2 = load_system(CONFIGS / "system1.yaml"), load_system(CONFIGS / "system2.yaml")
    assert (s1.robot.model, s1.camera.model) == ("elite_ec66", "ainstec_pro_l_200")
    assert (s2.robot.model, s2.camera.model) == ("dobot_cr5", "realsense_d455")
    assert s1.camera.resolution.width == 1624 and s2.camera.resolution.width == 1280


def test_wrong_type_missing_key_and_unknown_key_are_each_named(config_copy):
    _edit(config_copy / "robots" / "elite_ec66.yaml", lambda d: d["limits"]["velocity"].__setitem__(2, "fast"))

    def break_system(d):
        del d["place"]["bin_min"]
        d["motion"]["lift_hieght_m"] = d["motion"].pop("lift_height_m")

    _edit(config_copy / "system1.yaml", break_system)
    with pytest.raises(ConfigError) as exc:
        load_system(config_copy / "system1.yaml")
    paths = {p.path: p for p in exc.value.problems}
    assert set(paths) == {"robot.limits.velocity[2]", "place.bin_min", "motion.lift_hieght_m"}
    assert paths["robot.limits.velocity[2]"].file.endswith("robots/elite_ec66.yaml")
    assert paths["robot.limits.velocity[2]"].found == "'fast'"
    assert "required" in paths["place.bin_min"].expected
    assert "unknown" in paths["motion.lift_hieght_m"].expected


def test_rotation_must_be_a_rotation(config_copy):
    _edit(config_copy / "system2.yaml",
          lambda d: d["camera"]["T_base_cam"].__setitem__("R", [[1, 0, 0], [0, 1, 0], [0, 0, 2]]))
    with pytest.raises(ConfigError) as exc:
        load_system(config_copy / "system2.yaml")
    assert [p.path for p in exc.value.problems] == ["camera.T_base_cam.R"]


def test_unknown_device_model_lists_the_available_ones(config_copy):
    _edit(config_copy / "system1.yaml", lambda d: d["robot"].__setitem__("model", "elite_ec99"))
    with pytest.raises(ConfigError) as exc:
        load_system(config_copy / "system1.yaml")
    (problem,) = exc.value.problems
    assert problem.path == "robot.model" and "elite_ec66" in problem.expected


def test_place_outside_workspace_is_refused(config_copy):
    _edit(config_copy / "system1.yaml", lambda d: d["place"].__setitem__("xyz", [2.0, 0.0, 0.2]))
    with pytest.raises(ConfigError, match="outside the workspace box"):
        load_system(config_copy / "system1.yaml")


def test_yaml_syntax_error_names_the_line(tmp_path):
    bad = tmp_path / "system.yaml"
    bad.write_text("name: x\nrobot: [unclosed\n")
    with pytest.raises(ConfigError, match=r"line \d+"):
        load_system(bad)


def test_cli_validate_exit_codes_and_no_traceback(config_copy):
    def break_three(d):
        d["workspace"]["min"][1] = "a"  # wrong type
        del d["camera"]["T_base_cam"]["T"]  # missing key
        d["cell"]["max_atempts_per_spot"] = 3  # unknown key (typo)

    _edit(config_copy / "system1.yaml", break_three)
    cmd = [sys.executable, "-m", "cell.cli", "validate", "--config"]
    bad = subprocess.run(cmd + [str(config_copy / "system1.yaml")], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2
    for path in ("workspace.min[1]", "camera.T_base_cam.T", "cell.max_atempts_per_spot"):
        assert f"system1.yaml: {path}: expected" in bad.stdout
    assert "Traceback" not in bad.stdout + bad.stderr
    good = subprocess.run(cmd + [str(CONFIGS / "system2.yaml")], capture_output=True, text=True, cwd=REPO)
    assert good.returncode == 0 and re.match(r"^OK ", good.stdout)
