"""VDA 5050 glue for the agent core: robot status out, the order's current node in as the navigation goal."""

from __future__ import annotations

import math

from assistloc_host.agent.core import RobotAgent
from assistloc_host.fleet.vda5050.agent import NavGoal, RobotStatus


def robot_status(agent: RobotAgent, t: float) -> RobotStatus:
    """The agent's driving estimate as VDA 5050 sees it; the localization score falls with the position sigma."""
    cfg = agent.cfg
    if not agent.ready:
        return RobotStatus(*cfg.initial_pose, position_initialized=False, localization_score=0.0)
    p = agent.pose(t)
    sigma = math.sqrt(max(p.cov[0, 0] + p.cov[1, 1], 0.0))
    status = RobotStatus(x=p.x, y=p.y, theta=p.yaw, vx=p.v * math.cos(p.yaw), vy=p.v * math.sin(p.yaw),
                         omega=p.w, localization_score=max(0.0, 1.0 - sigma / cfg.score_sigma))
    if agent.battery_v is not None:
        lo, hi = cfg.battery_empty_v, cfg.battery_full_v
        status.battery_voltage = agent.battery_v
        status.battery_charge = 100.0 * min(1.0, max(0.0, (agent.battery_v - lo) / (hi - lo)))
    return status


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
