"""Agent TOML configuration: a full file loads; every mistake is named; the robot's hardware comes from its
robot.toml."""

import math

import pytest

from assistloc_host.agent.config import ConfigError, load_agent_config
from assistloc_host.robot import DEFAULT

GOOD = """
robot_id = "client-1"
role = "client"
fleet = "lab"
device = "/dev/ttyACM0"
initial_pose = [-1.0, -1.0, 0.5]
range_sigma = 0.05
robot = "robot.toml"
beacons = [
  { id = 1, x = -2.0, y = 4.0, z = 5.0 },
  { id = 2, x = -2.0, y = -4.0, z = 5.0 },
  { id = 3, x = 2.0, y = 0.0, z = 5.0 },
]

[nav]
controller = "go_to_point"
max_speed = 0.5

[broker]
url = "mqtt://127.0.0.1:1883"
username = "client-1"
password = "secret"

[fingerprint]
resolution = 0.2
tile_size = 2.0
"""


ROBOT = """
[wheels]
radius = 0.035
radius_left = 0.036
base = 0.21

[got]
receiver = [0.05, 0.0, 0.25]

[lidar]
pose = [0.1, 0.0, 3.14159]
"""


def write(tmp_path, text):
    (tmp_path / "robot.toml").write_text(ROBOT)
    p = tmp_path / "agent.toml"
    p.write_text(text)
    return p


def test_a_complete_file_loads_with_its_values(tmp_path):
    cfg = load_agent_config(write(tmp_path, GOOD))
    assert cfg.robot_id == "client-1" and cfg.role == "client" and cfg.fleet == "lab"
    assert cfg.initial_pose == (-1.0, -1.0, 0.5)
    assert sorted(cfg.beacons) == [1, 2, 3] and cfg.beacons[3].x == 2.0
    assert cfg.odometry.wheel_radius_left == 0.036 and cfg.odometry.wheel_radius_right == 0.035
    assert cfg.odometry.counts_per_rev == DEFAULT.wheels.counts_per_rev
    assert cfg.receiver_z == 0.25 and cfg.receiver_xy == (0.05, 0.0)
    assert cfg.slam.laser_pose == (0.1, 0.0, 3.14159)
    assert cfg.nav.controller == "go_to_point" and cfg.nav.max_speed == 0.5
    assert cfg.broker.username == "client-1"
    assert cfg.fingerprint.resolution == 0.2
    assert math.isclose(cfg.cmd_timeout_s, 0.25)
    assert not cfg.reference_check.absolute_weak_axis
    weak = load_agent_config(write(tmp_path, GOOD + "\n[reference_check]\nabsolute_weak_axis = true\n"))
    assert weak.reference_check.absolute_weak_axis and weak.reference_check.gate_chi2 == 13.82


@pytest.mark.parametrize("change, words", [
    (("role = \"client\"", "role = \"boss\""), "role"),
    (("fleet = \"lab\"", "fleet = \"lab\"\nestimators = \"all\""), r"estimators must be one of \('compare', 'drive'\)"),
    (("controller = \"go_to_point\"", "controller = \"teleport\""), "nav.controller"),
    (("robot = \"robot.toml\"", "robot = \"nope.toml\""), "nope.toml: no such robot file"),
    (("robot = \"robot.toml\"", "robot = 3"), "robot must be the path"),
    (("[nav]", "[odometry]\nwheel_base = 0.2\n[nav]"), r"odometry describes the robot.*\[wheels\]"),
    (("range_sigma = 0.05", "receiver_z = 0.2"), r"receiver_z describes the robot.*\[got\] receiver"),
    (("[broker]", "[slam]\nlaser_pose = [0.0, 0.0, 0.0]\n[broker]"), r"slam.laser_pose describes the robot"),
    (("[nav]", "[nav]\nmax_sped = 1"), "max_sped"),
    (("fleet = \"lab\"", "fleat = \"lab\""), "fleat"),
    (("initial_pose = [-1.0, -1.0, 0.5]", "initial_pose = [1, 2]"), "initial_pose"),
    (("resolution = 0.2", "resolution = 0.3"), "tile_size"),
    (("robot_id = \"client-1\"\n", ""), "robot_id"),
])
def test_mistakes_are_named(tmp_path, change, words):
    with pytest.raises(ConfigError, match=words):
        load_agent_config(write(tmp_path, GOOD.replace(*change)))


def test_missing_and_broken_files_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_agent_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_agent_config(write(tmp_path, "role = [unclosed"))


@pytest.mark.parametrize("change, words", [
    (("range_sigma = 0.05", "range_sigma = nan"), "range_sigma must be a finite number"),
    (("range_sigma = 0.05", "range_sigma = inf"), "range_sigma must be a finite number"),
    (("range_sigma = 0.05", "range_sigma = \"high\""), "range_sigma must be a number"),
    (("range_sigma = 0.05", "range_sigma = true"), "range_sigma must be a number"),
    (("max_speed = 0.5", "max_speed = 1e300"), r"\[nav\]: max_speed must be <= 5"),
    (("max_speed = 0.5", "max_speed = -0.5"), "max_speed must be > 0"),
    (("range_sigma = 0.05", "range_sigma = 0.05\ncmd_timeout_s = 65.5"), "cmd_timeout_s must be <= 60"),
    (("range_sigma = 0.05", "range_sigma = 0.05\nrange_gate = [11.0, 1.0]"), "min < max"),
    (("initial_pose = [-1.0, -1.0, 0.5]", "initial_pose = [-1.0, nan, 0.5]"), r"initial_pose\[1\]"),
    (("url = \"mqtt://127.0.0.1:1883\"", "url = 1883"), r"\[broker\]: url must be a string"),
    (("tile_size = 2.0", "tile_size = 2.0\nkernel_sigma = -inf"), "kernel_sigma must be a finite"),
    (("{ id = 3, x = 2.0, y = 0.0, z = 5.0 }", "{ id = 3, x = nan, y = 0.0, z = 5.0 }"), "beacon 3: coordinate x"),
    (("[broker]", "[slam]\nresolution = nan\n[broker]"), r"\[slam\]: resolution must be a finite"),
    (("[broker]", "[slam]\n[slam.matcher]\nno_such_key = 1\n[broker]"), "no_such_key"),
    (("[broker]", "[slam]\nsurface_follow_gap = -1.0\n[broker]"), r"\[slam\]: surface_follow_gap must be > 0"),
    (("[broker]", "[slam]\nrebuild_check_offset = 0.0\n[broker]"), r"\[slam\]: rebuild_check_offset must be > 0"),
    (("[broker]", "[slam]\nrebuild_share_budget_m = -2.0\n[broker]"), "rebuild_share_budget_m must be > 0"),
    (("[broker]", "[reference_check]\ngate_chi2 = 0.0\n[broker]"), r"\[reference_check\]: gate_chi2 must be > 0"),
    (("[broker]", "[reference_check]\nabsolute_weak_axis = 1\n[broker]"), "absolute_weak_axis must be true or false"),
])
def test_wrong_types_non_finite_and_out_of_range_values_are_named(tmp_path, change, words):
    """Issue 15: 15.7k wrong-type or out-of-range values were accepted (NaN crashed later, deep inside)."""
    text = GOOD.replace(*change)
    assert text != GOOD
    with pytest.raises(ConfigError, match=words) as err:
        load_agent_config(write(tmp_path, text))
    assert str(tmp_path / "agent.toml") in str(err.value)


def test_binary_and_directory_files_are_config_errors(tmp_path):
    binary = tmp_path / "agent.toml"
    binary.write_bytes(b"\x89\xbe\x00\xff" * 50)
    with pytest.raises(ConfigError, match="not a text file"):
        load_agent_config(binary)
    with pytest.raises(ConfigError, match="is a directory"):
        load_agent_config(tmp_path)
