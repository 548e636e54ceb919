"""A stall while driving forward as a contact measurement (`NavConfig.contact_update`, issue 12ze): the filter's
update at a known wall, the navigator's one signal per stall trip, and the agent handing it to the estimate it
steers by only."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.config import AgentConfig, NavConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.agent.estimators import DRIVE_VARIANT, RANGE_VARIANTS
from assistloc_host.localization import MagCalibration
from assistloc_host.localization.ekf import wrap_angle
from assistloc_host.nav.go_to_point import GoToPoint
from assistloc_host.nav.navigator import DONE, FAILED, NO_PROGRESS, Navigator
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.ranging.contact import front_contact, obstacle_points
from assistloc_host.ranging.range_filter import HEADING_BIAS, RangeFilterConfig, RangeLocalizer

from test_agent_core import BEACONS, Wheels, mag_raw
from test_nav_progress import DT, Unicycle

RES = 0.05
RADIUS = 0.15
STANDOFF = RADIUS + 0.5 * RES


def shelf_map() -> OccupancyMap:
    """20 x 4 m at 5 cm, a shelf row's south face at y = 2.8 (cells from row 56 up)."""
    occ = np.zeros((80, 400), bool)
    occ[56:, :] = True
    return OccupancyMap.from_occupied(occ, RES, (0.0, 0.0))


def walked_filter(yaw: float = 0.3) -> RangeLocalizer:
    """An estimate 1.13 m south of a robot pressed against the row (truth y = 2.65), stated sigma 6 cm, with a
    beacon bias correlated with y as fused ranges from a beacon to the north leave it: they fix |p - b| + bias, so a
    position further north goes with a larger bias."""
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.06))
    f.start_at(0.0, (5.0, 1.52, yaw), np.diag([0.05 ** 2, 0.06 ** 2, 0.05 ** 2]))
    h = f.bank[0]
    j = f._add_bias(h, "205")
    h.P[1, j] = h.P[j, 1] = 0.5 * 0.06 * 0.06  # correlation +0.5
    return f


def test_a_contact_at_a_known_wall_puts_the_estimate_on_it_and_its_covariance_says_so():
    f = walked_filter()
    P0 = f.bank[0].P.copy()
    got = f.contact(0.0, obstacle_points(shelf_map(), 5.0, 1.52, 1.5), STANDOFF, RES, 1.5)
    assert got is not None
    (x, y, yaw), P = f.pose()
    assert abs(y - 2.65) < 0.03  # the true across-wall position, from 1.13 m off
    assert abs(x - 5.0) < 0.03 and yaw == pytest.approx(0.3)  # along the wall: no information, no move
    assert got.contact.normal[1] == pytest.approx(-1.0, abs=0.05) and got.contact.offset == pytest.approx(1.13,
                                                                                                      abs=0.03)
    assert got.scale == pytest.approx((1.13 / 2) ** 2 / 0.06 ** 2, rel=0.1)  # inflated to offset = 2 sigma first
    assert math.sqrt(P[1, 1]) <= RES  # then as sure across the wall as a cell
    assert P[0, 0] == pytest.approx(P0[0, 0], rel=0.05)  # along it as before
    h = f.bank[0]
    bias = h.x[h.slot["205"]]
    assert bias > 0.1  # the north beacon's range was long: its bias takes part of the excess
    assert h.P[h.slot["205"], h.slot["205"]] > P0[h.slot["205"], h.slot["205"]]  # and is less sure of itself
    assert np.all(np.linalg.eigvalsh(h.P) > 0)


def test_a_second_contact_at_the_same_place_needs_no_inflation_and_moves_nothing():
    f = walked_filter()
    pts = obstacle_points(shelf_map(), 5.0, 1.52, 1.5)
    f.contact(0.0, pts, STANDOFF, RES, 1.5)
    (x, y, _), _ = f.pose()
    got = f.contact(0.0, pts, STANDOFF, RES, 1.5)
    assert got.scale == 1.0 and abs(f.pose()[0][1] - y) < 0.01


def test_no_obstacle_in_reach_or_in_front_leaves_the_state_unchanged_and_says_so():
    occ = shelf_map()
    for yaw, reach in ((0.3, 0.5), (-math.pi / 2, 1.5)):  # the row 1.3 m away; the row behind the heading
        f = walked_filter(yaw)
        x0, P0 = f.bank[0].x.copy(), f.bank[0].P.copy()
        assert f.contact(0.0, obstacle_points(occ, 5.0, 1.52, reach), STANDOFF, RES, reach) is None
        assert np.array_equal(f.bank[0].x, x0) and np.array_equal(f.bank[0].P, P0)
    assert front_contact(np.zeros((0, 2)), 0.0, 0.0, 0.0, 0.1, STANDOFF, 1.5) is None


def test_the_front_arc_is_widened_by_the_heading_sigma():
    pts = np.array([[-0.1, 1.0]])  # 5.7 deg behind the side of a robot heading along x
    assert front_contact(pts, 0.0, 0.0, 0.0, 0.0, STANDOFF, 1.5) is None
    assert front_contact(pts, 0.0, 0.0, 0.0, math.radians(3.0), STANDOFF, 1.5) is not None


def test_the_navigator_signals_a_forward_stall_once_per_trip_and_never_otherwise():
    nav = Navigator(controller=GoToPoint(0.5, 0.7))
    robot = Unicycle(wall_x=1.0)
    nav.set_goals([(3.0, 0.0)])
    signals, t = [], 0.0
    while nav.progress.state != FAILED and t < 120.0:
        v, w = nav.update(t, robot.pose, None, robot.odom)
        if nav.stalled_forward:
            signals.append((t, nav.progress.state))
        robot.step(v, w)
        t += DT
    # two trips (the recovery, then the failure), one signal each
    assert [s for _, s in signals] == [NO_PROGRESS, FAILED]


class WalledWheels(Wheels):
    """Wheels on a robot whose body stops at a wall x = wall_x (footprint 0.15 m): blocked, the wheels stall."""

    def __init__(self, yaw: float, wall_x: float) -> None:
        super().__init__(yaw)
        self.wall_x = wall_x

    def step(self, left: float, right: float, dt: float) -> tuple[int, int]:
        r = 0.5 * (left + right) * 0.5 * 0.065  # forward speed at about the default wheel radius
        if self.x + RADIUS + r * math.cos(self.yaw) * dt > self.wall_x and math.cos(self.yaw) > 0 and r > 0:
            left = right = 0.0
        return super().step(left, right, dt)


def _client(contact: bool) -> tuple[RobotAgent, WalledWheels]:
    cal = MagCalibration.fit([mag_raw(a) for a in np.linspace(-math.pi, math.pi, 72, endpoint=False)],
                             north_yaw=0.0)
    cal.mounting_yaw += wrap_angle((cal.heading(mag_raw(0.0)) or 0.0))
    # the agent believes it starts at x = 0; it stands at x = 0.5 (a start pose 0.5 m off)
    agent = RobotAgent(AgentConfig(robot_id="c1", role="client", beacons=BEACONS, initial_pose=(0.0, 0.0, 0.0),
                                   magnetometer=cal.to_dict(), nav=NavConfig(contact_update=contact)))
    wheels = WalledWheels(0.0, 1.0)
    wheels.x = 0.5
    occ = np.zeros((40, 60), bool)
    occ[:, 40:44] = True  # a wall from x = 1.0 to 1.2
    agent.use_map(OccupancyMap.from_occupied(occ, RES, (-1.0, -1.0)))
    return agent, wheels


def _drive(agent: RobotAgent, wheels: WalledWheels, seconds: float) -> None:
    """100 Hz odometry, 75 Hz magnetometer and 20 Hz control, no ranges: only the contact can show the error."""
    cmd = agent.control(0.0)
    for k in range(1, int(seconds * 100) + 1):
        t = k / 100
        agent.on_odometry(t, *wheels.step(cmd.left, cmd.right, 0.01))
        if k % 4 != 0:
            agent.on_magnetometer(t, *mag_raw(wheels.yaw), 0)
        if k % 5 == 0:
            cmd = agent.control(t)


@pytest.mark.parametrize("contact", [True, False])
def test_a_stall_trip_gives_the_steering_estimate_one_contact_and_the_baselines_none(contact):
    agent, wheels = _client(contact)
    agent.set_goals([(0.6, 0.0)])  # in front of the wall on the map; truly 0.5 m further, into the wall
    _drive(agent, wheels, 20.0)
    steer = agent.bank.ranging[DRIVE_VARIANT["client"]]
    assert RANGE_VARIANTS[DRIVE_VARIANT["client"]]
    others = [est for v, est in agent.bank.ranging.items() if v != DRIVE_VARIANT["client"]]
    assert others and all(not est.contacts for est in others)
    state = agent.navigator.progress.state
    if not contact:  # stalled twice at the wall, still half a metre back in its belief
        assert not steer.contacts and state == FAILED and wheels.x == pytest.approx(1.0 - RADIUS, abs=0.02)
        assert agent.pose(20.0).x < 0.5
        return
    assert len(steer.contacts) == 1  # one trip: the estimate moved to the wall, the back-off and replan reached the goal
    t, got = steer.contacts[0]
    assert got is not None and got.before[0] < 0.5 and abs(got.after[0] - (1.0 - RADIUS)) < 0.03
    assert state == DONE and abs(agent.pose(20.0).x - wheels.x) < 0.03 and abs(wheels.x - 0.6) < 0.15


def test_an_aisle_with_both_shelves_nearly_as_near_is_ambiguous_and_changes_nothing():
    occ = np.zeros((80, 400), bool)
    occ[56:, :] = True  # the north shelf's face at y = 2.8
    occ[:4, :] = True  # the south one's at y = 0.2
    aisle = OccupancyMap.from_occupied(occ, RES, (0.0, 0.0))
    for y, taken in ((1.45, False), (1.95, True)):  # 1.35 / 1.25 m to the faces; 0.85 / 1.75 m
        f = walked_filter(0.0)
        h = f.bank[0]
        h.x[1] = y
        x0, P0 = h.x.copy(), h.P.copy()
        got = f.contact(0.0, obstacle_points(aisle, 5.0, y, 2.0), STANDOFF, RES, 2.0)
        assert got is not None and got.ambiguous == (not taken)
        assert np.array_equal(h.x, x0) == (not taken) and np.array_equal(f.bank[0].P, P0) == (not taken)
    assert abs(f.pose()[0][1] - 2.65) < 0.03  # the nearer shelf, far the likelier, was taken


def test_the_option_is_a_nav_key_of_the_agents_toml_and_on_by_default():
    from assistloc_host.agent.config import ConfigError, parse_agent_config
    base = {"robot_id": "c", "role": "client", "beacons": [{"id": 1, "x": 0.0, "y": 0.0, "z": 2.0}]}
    assert parse_agent_config(base).nav.contact_update is True
    assert parse_agent_config({**base, "nav": {"contact_update": False}}).nav.contact_update is False
    with pytest.raises(ConfigError, match="contact_update"):
        parse_agent_config({**base, "nav": {"contact_update": "yes"}})


def _bias_holding_the_yaw_error(true_yaw: float = 0.6) -> RangeLocalizer:
    """walked_filter's estimate (yaw 0.3, sigma 0.05 rad) given headings of the true yaw 0.6: with the bias's prior
    (0.2 rad) four times the yaw's, they move the heading-bias state, not the yaw (the 12zd split)."""
    f = walked_filter(0.3)
    for k in range(5):
        assert f.heading(0.0, true_yaw, math.radians(2.0) ** 2)
    return f


def test_reanchoring_the_heading_bias_at_a_contact_gives_the_yaw_what_the_headings_measured():
    pts = obstacle_points(shelf_map(), 5.0, 1.52, 1.5)
    off, on = _bias_holding_the_yaw_error(), _bias_holding_the_yaw_error()
    h = on.bank[0]
    j = h.slot[HEADING_BIAS]
    assert abs(h.x[2] - 0.3) < 0.05 and h.x[j] > 0.2  # the bias holds the yaw's error
    sum_var = h.P[2, 2] + 2.0 * h.P[2, j] + h.P[j, j]
    off.contact(0.0, pts, STANDOFF, RES, 1.5)
    got = on.contact(0.0, pts, STANDOFF, RES, 1.5, reanchor_heading=True)
    assert abs(off.pose()[0][2] - 0.6) > 0.2  # without: the yaw keeps its error
    assert abs(got.after[2] - 0.6) < 0.02 and abs(on.pose()[0][2] - 0.6) < 0.02  # with: the headings' yaw
    assert h.x[j] == 0.0 and h.P[j, j] == pytest.approx(on.config.heading_bias_sigma ** 2)
    assert np.all(h.P[j, :j] == 0.0) and np.all(h.P[j, j + 1:] == 0.0)  # the bias restarts from its prior alone
    assert h.P[2, 2] == pytest.approx(sum_var, rel=0.2)  # the yaw as sure as the headings made yaw + bias
    assert abs(on.pose()[0][1] - 2.65) < 0.03  # the contact's position as without
    assert np.all(np.linalg.eigvalsh(h.P) > 0)


def test_reanchoring_without_a_heading_bias_state_or_at_a_refused_contact_changes_nothing_more():
    pts = obstacle_points(shelf_map(), 5.0, 1.52, 1.5)
    a, b = walked_filter(), walked_filter()  # no heading yet: no heading-bias state
    a.contact(0.0, pts, STANDOFF, RES, 1.5)
    b.contact(0.0, pts, STANDOFF, RES, 1.5, reanchor_heading=True)
    assert np.array_equal(a.bank[0].x, b.bank[0].x) and np.array_equal(a.bank[0].P, b.bank[0].P)
    f = _bias_holding_the_yaw_error()
    f.bank[0].x[1] = 1.45  # the aisle of the test above, where the two shelves are nearly as likely: refused
    occ = np.zeros((80, 400), bool)
    occ[56:, :] = occ[:4, :] = True
    aisle = OccupancyMap.from_occupied(occ, RES, (0.0, 0.0))
    x0 = f.bank[0].x.copy()
    got = f.contact(0.0, obstacle_points(aisle, 5.0, 1.45, 2.0), STANDOFF, RES, 2.0, reanchor_heading=True)
    assert got is not None and got.ambiguous and np.array_equal(f.bank[0].x, x0)


def test_the_reanchoring_is_a_nav_key_of_the_agents_toml_and_off_by_default():
    from assistloc_host.agent.config import ConfigError, parse_agent_config
    base = {"robot_id": "c", "role": "client", "beacons": [{"id": 1, "x": 0.0, "y": 0.0, "z": 2.0}]}
    assert parse_agent_config(base).nav.contact_heading_reanchor is False
    assert parse_agent_config({**base, "nav": {"contact_heading_reanchor": True}}).nav.contact_heading_reanchor
    with pytest.raises(ConfigError, match="contact_heading_reanchor"):
        parse_agent_config({**base, "nav": {"contact_heading_reanchor": "yes"}})
