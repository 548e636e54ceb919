"""Agent configuration: one TOML file per robot (`assistloc agent --config FILE`), checked with clear errors.

What the robot *is* (wheels, sensor mounts, magnetometer calibration) comes from its robot.toml (`robot = FILE`,
assistloc_host.robot); this file says where it is plugged in, where it starts and how it estimates and drives."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from assistloc_host.agent.estimators import ESTIMATOR_SETS
from assistloc_host.agent.reference import ReferenceCheckConfig
from assistloc_host.errors import UserInputError
from assistloc_host.fingerprint.map import FingerprintConfig
from assistloc_host.localization import BeaconTable, OdometryConfig, load_beacons
from assistloc_host.robot import DEFAULT as ROBOT
from assistloc_host.robot import Robot, RobotFileError, load_robot
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.validation import NON_NEGATIVE, POSITIVE, Range, build, read_toml

ROLES = ("lead", "client")
CONTROLLERS = ("pure_pursuit", "go_to_point")


class ConfigError(UserInputError):
    """The agent configuration is wrong; the message names the file and the key."""


@dataclass(frozen=True)
class BrokerConfig:
    url: str = "mqtt://127.0.0.1:1883"  # "embedded" or "embedded://host:port" starts a broker inside the agent
    username: str | None = None
    password: str | None = None


@dataclass(frozen=True)
class NavConfig:
    controller: str = "pure_pursuit"
    max_speed: float = 0.25  # m/s (thesis lead 0.25, client 0.5)
    max_turn_rate: float = 0.4  # rad/s (thesis lead 0.4, client 0.7)
    goal_tolerance: float = 0.1  # m
    robot_radius: float = 0.15  # m
    safety_distance: float = 0.2  # m, lidar robots only
    reach_deviation: float | None = None  # m: a new VDA 5050 order's first node must lie this close to the robot
    # ("trivially reachable"); None: the node's allowedDeviationXy, else 0.2 m
    # A stall while driving forward (the navigator's watchdog, wheels stalled) is a contact of the footprint with an
    # obstacle of the lead's shared map in front: the assisted filter the client steers by takes it as a measurement
    # (`RangeLocalizer.contact`). Measured on every built-in at seeds 1-5 (docs/localization.md, issue 12ze): the four
    # stalling clients better or equal, every other run equal to the bit; on. A robot whose encoders cannot tell a
    # stall from slip turns it off
    contact_update: bool = True
    # At a contact taken, the heading-bias state is re-anchored on its prior (`RangeLocalizer.contact`,
    # reanchor_heading): the yaw takes yaw + bias, so what the headings measured is kept, and the bias restarts at 0
    # with its prior variance. Before the contacts the bias held the yaw's error (ws1 `client` yaw -16.9 deg with
    # bias +13.7; docs/localization.md, issue 12zf). Measured: wl4 `client` with detour_per_obstacle 0.3222 -> 0.1473 m
    # (no longer stalls), ws1 `client` 0.3514 -> 0.5035 m and ws4 `client` 0.4519 -> 0.4678 m (the ranges turn the yaw
    # away again within 12-20 s): mixed, off
    contact_heading_reanchor: bool = False


@dataclass(frozen=True)
class AgentConfig:
    robot_id: str
    role: str
    beacons: BeaconTable
    fleet: str = "default"
    device: str | None = None  # pyserial URL of the board
    lidar: str | None = None  # pyserial URL of the RPLidar (lead)
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # map frame, where the robot is switched on
    initial_sigma: tuple[float, float, float] = (0.05, 0.05, math.radians(3.0))
    receiver_z: float = ROBOT.got.receiver[2]  # GoT receiver height above the floor (m)
    receiver_xy: tuple[float, float] = ROBOT.got.receiver[:2]  # GoT receiver on base_link, forward and left (m)
    range_sigma: float = 0.05  # GoT range noise assumed by the solver (m)
    # Ranges outside this gate are dropped (thesis: 1..10 m). Set it past the receiver's own reporting limit:
    # a beacon that is sometimes in and sometimes out changes the fix's systematic error from pass to pass.
    range_gate: tuple[float, float] = (1.0, 11.0)
    temperature_c: float | None = None  # for the speed of sound; None: 343 m/s
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    magnetometer: dict[str, Any] | None = None  # MagCalibration.to_dict(); None: calibrate at start-up
    fingerprint: FingerprintConfig = field(default_factory=FingerprintConfig)
    fingerprint_db: str | None = None  # SQLite file (lead: the map; client: its replica)
    slam: SlamConfig = field(default_factory=SlamConfig)
    reference_check: ReferenceCheckConfig = field(default_factory=ReferenceCheckConfig)  # lead: before it maps
    nav: NavConfig = field(default_factory=NavConfig)
    broker: BrokerConfig = field(default_factory=BrokerConfig)
    battery_empty_v: float = 6.4  # battery voltage reported as 0 % / 100 % charge (2S Li-ion)
    battery_full_v: float = 8.4
    score_sigma: float = 0.5  # m: position sigma at which the VDA 5050 localizationScore reaches 0
    control_rate_hz: float = 20.0
    cmd_timeout_s: float = 0.25
    record: str | None = None  # MCAP file
    # "compare": every estimator variant of the report side by side (the experiment); "drive": only the one the
    # robot steers by (a deployed robot: about a third of a client's CPU, bench/agent_cpu.py)
    estimators: str = "compare"

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ConfigError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.nav.controller not in CONTROLLERS:
            raise ConfigError(f"nav.controller must be one of {CONTROLLERS}, got {self.nav.controller!r}")
        if self.estimators not in ESTIMATOR_SETS:
            raise ConfigError(f"estimators must be one of {ESTIMATOR_SETS}, got {self.estimators!r}")
        if not self.robot_id:
            raise ConfigError("robot_id must not be empty")


# Ranges of the keys that have one (metres, seconds, volts); every number is also checked finite, every key typed.
_P, _NN = POSITIVE, NON_NEGATIVE
RANGES: dict[str, dict[str, Range]] = {
    "": {"range_sigma": (0.0, 10.0, True), "range_gate": (0.0, 100.0, False),
         "temperature_c": (-60.0, 80.0, False), "initial_sigma": _P, "battery_empty_v": (0.0, 100.0, True),
         "battery_full_v": (0.0, 100.0, True), "score_sigma": _P, "control_rate_hz": (1.0, 1000.0, False),
         # the board's command watchdog accepts 20 ms..60 s (device/lib/firmware.py)
         "cmd_timeout_s": (0.02, 60.0, False)},
    "nav": {"max_speed": (0.0, 5.0, True), "max_turn_rate": (0.0, 20.0, True), "goal_tolerance": _P,
            "robot_radius": _P, "safety_distance": _NN},
    "fingerprint": {"resolution": _P, "tile_size": _P, "kernel_sigma": _P, "kernel_radius": _NN,
                    "max_ref_std": _P, "max_error": _P, "floor_std": _NN, "gate_min_n": _NN,
                    "neighbour_gate": _P, "restart_after": (1.0, None, False), "n_cap": (1.0, None, False),
                    "n_half": _P, "w0": _P, "prior_std": _P},
    "slam": {"resolution": _P, "levels": (1.0, 8.0, False), "min_range": _NN, "max_range": _P,
             "map_max_range": _P, "match_max_range": _P, "match_min_points": _NN, "update_distance": _NN,
             "update_yaw": _NN, "max_match_points": (1.0, None, False), "submap_keyframes": (1.0, None, False),
             "loop_every": (1.0, None, False), "loop_min_gap": _NN, "loop_radius": _NN, "odom_sigma_along": _P,
             "surface_max_gap": _P, "surface_follow_gap": _P, "rebuild_check_offset": _P,
             "rebuild_share_budget_m": _P},
    "reference_check": {"gate_chi2": _P, "window_s": _P, "odom_frac": _NN, "odom_floor": _P, "hold_s": _NN},
}
LENGTHS = {"": {"initial_pose": 3, "initial_sigma": 3, "range_gate": 2}}
SECTIONS = {"fingerprint": FingerprintConfig, "nav": NavConfig, "broker": BrokerConfig, "slam": SlamConfig,
            "reference_check": ReferenceCheckConfig}
# Keys that describe the robot: robot.toml has them (docs/robot.md); here they would be a second copy.
IN_ROBOT_FILE = {"odometry": "[wheels]", "receiver_z": "[got] receiver", "receiver_xy": "[got] receiver",
                 "magnetometer": "[magnetometer.calibration]", "slam.laser_pose": "[lidar] pose"}


def load_agent_config(path: str | Path, robot: str | Path | None = None) -> AgentConfig:
    """Read and check one robot's TOML configuration; `robot` (a robot.toml) replaces the file's `robot` key."""
    return load_agent(path, robot)[0]


def load_agent(path: str | Path, robot: str | Path | None = None) -> tuple[AgentConfig, Robot]:
    """The agent's configuration and the robot it runs: `robot` if given, else the file's `robot` key, else the
    defaults."""
    path = Path(path)
    data = read_toml(path, ConfigError)
    description = _robot_of(path, data, robot)
    return parse_agent_config(data, str(path), description), description


def _robot_of(path: Path, data: dict[str, Any], robot: str | Path | None) -> Robot:
    """Pops the file's `robot` key when a robot file is used (beside the agent file if relative)."""
    named = data.get("robot")
    if robot is None and isinstance(named, str):
        robot = path.parent / named
    if robot is None:
        return ROBOT
    data.pop("robot", None)
    try:
        return load_robot(robot)
    except RobotFileError as e:
        raise ConfigError(f"{path}: robot: {e}") from None


def parse_agent_config(data: dict[str, Any], where: str = "config", robot: Robot = ROBOT) -> AgentConfig:
    """AgentConfig from a parsed TOML table and the robot it runs: every key known, typed, finite and in range
    (ConfigError names it)."""
    data = dict(data)
    for key in ("robot_id", "role", "beacons"):
        if key not in data:
            raise ConfigError(f"{where}: missing key {key!r}")
    if "robot" in data:
        raise ConfigError(f"{where}: robot must be the path of a robot.toml file, got {data['robot']!r}")
    for key, there in IN_ROBOT_FILE.items():
        section, _, name = key.rpartition(".")
        table = data.get(section) if section else data
        if isinstance(table, dict) and name in table:
            raise ConfigError(f"{where}: {key} describes the robot: give it in robot.toml as {there} "
                              f"and name that file with `robot = FILE` (docs/robot.md)")
    try:
        beacons = load_beacons(data.pop("beacons"))
    except (ValueError, TypeError, KeyError) as e:
        raise ConfigError(f"{where}: beacons: {e}") from None
    kwargs: dict[str, Any] = {"beacons": beacons, "odometry": robot.odometry(), "receiver_z": robot.got.receiver[2],
                              "receiver_xy": robot.got.receiver[:2], "magnetometer": robot.mag_calibration()}
    for key, cls in SECTIONS.items():
        if key in data:
            kwargs[key] = build(cls, data.pop(key), f"{where}: [{key}]", RANGES.get(key), LENGTHS.get(key),
                                error=ConfigError, **({"laser_pose": robot.lidar.pose} if key == "slam" else {}))
    if "slam" not in kwargs:
        kwargs["slam"] = SlamConfig(laser_pose=robot.lidar.pose)
    cfg = build(AgentConfig, data, where, RANGES[""], LENGTHS[""], error=ConfigError, **kwargs)
    low, high = cfg.range_gate
    if not low < high:
        raise ConfigError(f"{where}: range_gate must be [min, max] with min < max, got {list(cfg.range_gate)}")
    if not cfg.battery_empty_v < cfg.battery_full_v:
        raise ConfigError(f"{where}: battery_empty_v must be below battery_full_v")
    return cfg

