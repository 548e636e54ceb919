"""Progress watchdog: a robot pushing against a wall is caught, backs off, replans once and fails its route with
the position in the error; slow, turning, paused and parked robots are left alone; VDA 5050 reports it."""

import json
import math

import pytest

from assistloc_host.agent.orders import navigation_error
from assistloc_host.fleet.vda5050 import RobotStatus, Vda5050Agent, Vda5050Schemas
from assistloc_host.nav.go_to_point import GoToPoint
from assistloc_host.nav.navigator import DONE, DRIVING, FAILED, NO_PROGRESS, Navigator
from assistloc_host.nav.progress import NO_PROGRESS as WHY_NO_PROGRESS, STALLED, ProgressConfig, ProgressWatchdog

DT = 0.05  # the lockstep experiment's control period
CFG = ProgressConfig()


class Unicycle:
    """Kinematic robot; a wall at x = wall_x stops the body (the disc of radius 0.15 touches it). Encoders: the
    wheels turn with the body (stall: a blocked motor stops) or spin freely (slip: they report the command)."""

    def __init__(self, pose=(0.0, 0.0, 0.0), wall_x=math.inf, slip=False):
        self.x, self.y, self.yaw = pose
        self.wall_x = wall_x
        self.slip = slip
        self.odom = (0.0, 0.0)

    @property
    def pose(self):
        return self.x, self.y, self.yaw

    def step(self, v, w):
        nx = self.x + v * math.cos(self.yaw) * DT
        ny = self.y + v * math.sin(self.yaw) * DT
        if nx + 0.15 > self.wall_x:  # the whole step is refused, as the simulator's physics does
            self.odom = (v, w) if self.slip else (0.0, 0.0)
            return
        self.x, self.y, self.yaw = nx, ny, self.yaw + w * DT
        self.odom = (v, w)


def run(nav, robot, t0=0.0, t_max=120.0, stop_on=(DONE, FAILED), encoders=True):
    """Closed loop at DT; returns (t, state, v) rows."""
    rows, t = [], t0
    while t < t0 + t_max:
        v, w = nav.update(t, robot.pose, None, robot.odom if encoders else None)
        rows.append((t, nav.progress.state, v))
        robot.step(v, w)
        t += DT
        if nav.progress.state in stop_on:
            break
    return rows


def first(rows, state):
    return next((t for t, s, _ in rows if s == state), None)


def test_robot_pushing_against_a_wall_backs_off_once_then_fails_with_the_note():
    nav = Navigator(controller=GoToPoint(0.5, 0.7))
    robot = Unicycle(wall_x=1.0)
    nav.set_goals([(3.0, 0.0)])
    rows = run(nav, robot)
    t_contact = 0.85 / 0.5  # facing the goal, it drives at once and touches the wall at x = 0.85
    t_stuck = first(rows, NO_PROGRESS)
    assert t_stuck is not None and t_stuck - t_contact <= CFG.stall_time + 0.5
    backing = [v for t, s, v in rows if s == NO_PROGRESS]
    assert min(backing) == pytest.approx(-CFG.backoff_speed)
    t_fail = first(rows, FAILED)
    # one recovery, then failure: bounded by two stall times, the back-off and the drive back to the wall
    assert t_fail is not None and t_fail - t_stuck <= CFG.stall_time + 2 * CFG.backoff_distance / 0.1 + 2.0
    err = nav.progress.error
    assert err.startswith("made no progress for ") and "at (0.85, 0.00)" in err and STALLED in err
    stuck_s = float(err.split()[4])  # since its last progress, before the recovery: about since the contact
    assert t_fail - t_contact - 1.0 <= stuck_s <= t_fail - t_contact + 1.0
    assert nav.update(t_fail + 1.0, robot.pose, None, robot.odom) == (0.0, 0.0)  # stays stopped
    assert navigation_error(nav) == ("noProgress", "FATAL", err)


def test_wheels_spinning_in_place_are_caught_by_the_distance_check():
    """Slipping wheels report the commanded speed; only the estimate standing still shows the robot stuck."""
    nav = Navigator(controller=GoToPoint(0.5, 0.7))
    robot = Unicycle(wall_x=1.0, slip=True)
    nav.set_goals([(3.0, 0.0)])
    rows = run(nav, robot)
    t_stuck = first(rows, NO_PROGRESS)
    assert t_stuck is not None and CFG.window - 0.5 <= t_stuck - 1.7 <= CFG.window + 1.0
    assert nav.progress.state == FAILED and WHY_NO_PROGRESS in nav.progress.error


@pytest.mark.parametrize("encoders", [True, False])
def test_slow_steady_robot_is_not_stuck(encoders):
    """0.03 m/s, below the slowest speed the controllers command, for 50 s: no trip, the route is done."""
    nav = Navigator(controller=GoToPoint(0.03, 0.7))
    robot = Unicycle()
    nav.set_goals([(1.5, 0.0)])
    rows = run(nav, robot, t_max=80.0, encoders=encoders)
    assert nav.progress.state == DONE and first(rows, NO_PROGRESS) is None


def test_long_turn_in_place_is_not_stuck():
    """A slow half turn (pi / 0.1 rad/s = 31 s) commands no translation; the wheels turn as told."""
    nav = Navigator(controller=GoToPoint(0.25, 0.1))
    robot = Unicycle()
    nav.set_goals([(-1.0, 0.01)])
    rows = run(nav, robot, t_max=80.0)
    assert nav.progress.state == DONE and first(rows, NO_PROGRESS) is None


def test_paused_and_parked_robots_are_not_stuck():
    nav = Navigator(controller=GoToPoint(0.5, 0.7))
    robot = Unicycle()
    nav.set_goals([(4.0, 0.0)])
    run(nav, robot, t_max=2.0)
    nav.cancel()  # what a paused order does (agent.orders.GoalTracker)
    rows = run(nav, robot, t0=2.0, t_max=60.0)
    assert {s for _, s, _ in rows} == {"idle"}
    nav.set_goals([(4.0, 0.0)])  # resumed: 60 s standing must not count
    rows = run(nav, robot, t0=62.0)
    assert nav.progress.state == DONE and first(rows, NO_PROGRESS) is None
    rows = run(nav, robot, t0=rows[-1][0], t_max=60.0, stop_on=())  # at its station, route done
    assert {s for _, s, _ in rows} == {DONE}
    nav.hold()  # a robot placed for its sensors only
    rows = run(nav, robot, t0=200.0, t_max=60.0, stop_on=())
    assert {s for _, s, _ in rows} == {DONE}


def test_recovery_is_once_per_node_and_progress_resets_the_window():
    w = ProgressWatchdog()
    t = 0.0
    for _ in range(int(CFG.window / DT) - 10):  # nearly a window without progress
        assert w.update(t, (0.0, 0.0, 0.0), (2.0, 0.0), (0.5, 0.0), (0.5, 0.0)) is None
        t += DT
    assert w.update(t, (0.2, 0.0, 0.0), (2.0, 0.0), (0.5, 0.0), (0.5, 0.0)) is None  # progress: window restarts
    for _ in range(int(CFG.window / DT) - 2):
        t += DT
        assert w.update(t, (0.2, 0.0, 0.0), (2.0, 0.0), (0.5, 0.0), (0.5, 0.0)) is None
    t += 3 * DT
    assert w.update(t, (0.2, 0.0, 0.0), (2.0, 0.0), (0.5, 0.0), (0.5, 0.0)) == WHY_NO_PROGRESS
    with pytest.raises(ValueError, match="window"):
        ProgressConfig(window=0.0)


def test_vda5050_state_carries_the_error_once():
    schemas = Vda5050Schemas()
    agent = Vda5050Agent("acme", "r1", "maze", schemas)
    err = ("noProgress", "FATAL", "made no progress for 9 s at (0.85, 0.00) (wheels stalled, after one recovery)")
    for k in range(3):
        agent.update_robot(1_765_000_000.0 + k, RobotStatus(x=0.85, navigation_error=err))
    state = json.loads([o for o in agent.poll(1_765_000_003.0) if o.topic.endswith("/state")][0].payload)
    assert schemas.errors("state", state) == []
    assert [(e["errorType"], e["errorLevel"], e["errorDescription"]) for e in state["errors"]] == [err]


def test_navigation_error_only_while_stuck_or_failed():
    nav = Navigator(controller=GoToPoint(0.5, 0.7))
    assert navigation_error(nav) is None
    nav.set_goals([(1.0, 0.0)])
    nav.update(0.0, (0.0, 0.0, 0.0))
    assert nav.progress.state == DRIVING and navigation_error(nav) is None
