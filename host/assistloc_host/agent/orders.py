"""VDA 5050 glue for the agent core: robot status and factsheet out, the order's current node in as the
navigation goal, initPosition in as an estimator reset."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent.config import AgentConfig
from assistloc_host.agent.core import CALIBRATING, RobotAgent
from assistloc_host.fleet.vda5050.actions import ActionRegistry
from assistloc_host.fleet.vda5050.agent import MAX_ERRORS, NavGoal, RobotStatus, Vda5050Agent
from assistloc_host.fleet.vda5050.factsheet import RobotDescription, factsheet
from assistloc_host.fleet.vda5050.schemas import Vda5050Schemas
from assistloc_host.nav.navigator import FAILED, NO_PROGRESS, Navigator
from assistloc_host.nav.pure_pursuit import PurePursuitLimits

MANUFACTURER = "assistloc"
DEVIATION_SIGMAS = 2.0  # deviationRange: this many sigmas along the position covariance's major axis


def robot_status(agent: RobotAgent, t: float) -> RobotStatus:
    """The agent's driving estimate as VDA 5050 sees it: velocity in vehicle coordinates (a differential drive
    has no sideways speed), localizationScore falling with the position sigma, deviationRange from the
    covariance's major axis, the safety stop, and what the robot is busy with."""
    cfg = agent.cfg
    info = _information(agent)
    if not agent.ready:
        status = RobotStatus(*cfg.initial_pose, position_initialized=False, localization_score=0.0,
                             information=info)
    else:
        p = agent.pose(t)
        cov = np.asarray(p.cov, float)[:2, :2]
        sigma = math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))
        major = math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0)) if np.all(np.isfinite(cov)) else math.nan
        status = RobotStatus(x=p.x, y=p.y, theta=p.yaw, vx=p.v, vy=0.0, omega=p.w,
                             localization_score=max(0.0, 1.0 - sigma / cfg.score_sigma),
                             deviation_range=DEVIATION_SIGMAS * major, information=info,
                             field_violation=agent.safety_stopped,
                             fingerprint_samples=agent.counters.fingerprint_samples,
                             navigation_error=navigation_error(agent.navigator))
    if agent.battery_v is not None:
        lo, hi = cfg.battery_empty_v, cfg.battery_full_v
        status.battery_voltage = agent.battery_v     # V (the codec applies the frame's scale)
        status.battery_charge = 100.0 * min(1.0, max(0.0, (agent.battery_v - lo) / (hi - lo)))
    return status


def navigation_error(nav: Navigator) -> tuple[str, str, str] | None:
    """The navigator's trouble as a VDA 5050 error: stuck and recovering is a WARNING, a route it gave up is
    FATAL (the robot stands until the master cancels or replaces the order)."""
    prog = nav.progress
    if prog.error is None or prog.state not in (NO_PROGRESS, FAILED):
        return None
    kind = "noProgress" if prog.state == NO_PROGRESS or prog.error.startswith("made no progress") else "noPath"
    return kind, "WARNING" if prog.state == NO_PROGRESS else "FATAL", prog.error


def _information(agent: RobotAgent) -> tuple[tuple[str, str], ...]:
    info = []
    if not agent.ready:
        step = "spinning" if agent.state == CALIBRATING else "holding still"
        info.append(("magnetometerCalibration", f"calibrating the magnetometer ({step}); orders are refused "
                     f"until it is done"))
    if agent.role == "client" and not agent.fingerprints.tiles():
        info.append(("waitingForFingerprints", "no fingerprint tiles from the lead yet: GoT fixes are used "
                     "uncorrected"))
    return tuple(info)


def robot_description(cfg: AgentConfig) -> RobotDescription:
    """The factsheet's physical facts from the robot's configuration."""
    lead = cfg.role == "lead"
    accel = PurePursuitLimits().max_accel  # the controller ramps speed up and down at this rate
    return RobotDescription(
        series_name=f"assistloc-{cfg.role}",
        description=("lead robot: wheel odometry, HMC5883L magnetometer, RPLidar A1 SLAM, GamesOnTrack ultrasonic"
                     if lead else "client robot: wheel odometry, HMC5883L magnetometer, GamesOnTrack ultrasonic "
                     "patched with the lead's fingerprints (no VDA 5050 localizationType names it)"),
        speed_max=cfg.nav.max_speed, acceleration_max=accel, deceleration_max=accel,
        width=2 * cfg.nav.robot_radius, length=2 * cfg.nav.robot_radius, height_max=cfg.receiver_z,
        localization_types=("NATURAL",) if lead else ())


def vda_agent(cfg: AgentConfig, schemas: Vda5050Schemas | None = None, state_period: float = 1.0,
              visualization_period: float = 0.1) -> Vda5050Agent:
    """The robot's VDA 5050 core with its action registry and factsheet."""
    registry = ActionRegistry.for_role(cfg.role)
    sheet = factsheet(robot_description(cfg), registry, state_period, visualization_period, MAX_ERRORS)
    return Vda5050Agent(MANUFACTURER, cfg.robot_id, cfg.fleet, schemas or Vda5050Schemas(),
                        state_period=state_period, visualization_period=visualization_period,
                        reach_deviation_xy=cfg.nav.reach_deviation, actions=registry, factsheet=sheet)


def apply_init_position(agent: RobotAgent, vda: Vda5050Agent) -> None:
    """Hand an accepted initPosition to the estimators and report the outcome."""
    pose = vda.take_init_position()
    if pose is None:
        return
    try:
        agent.init_position(pose.x, pose.y, pose.theta)
    except ValueError as e:
        vda.init_position_done(str(e))
    else:
        vda.init_position_done()


class GoalTracker:
    """Keeps the navigator on the order's current node: a new node replaces the goal, none stops the robot."""

    def __init__(self) -> None:
        self._node: tuple[str, int] | None = None

    def apply(self, agent: RobotAgent, goal: NavGoal | None) -> None:
        key = None if goal is None else (goal.node_id, goal.sequence_id)
        if key == self._node:
            return
        self._node = key
        if goal is None:
            agent.navigator.cancel()
        else:
            agent.set_goals([(goal.x, goal.y)])
