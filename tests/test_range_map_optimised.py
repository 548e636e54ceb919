"""The lead's range-map pings re-placed on its SLAM's optimised trajectory (FingerprintConfig.reference_optimised,
RobotAgent.place_on_optimised_trajectory): the cells rebuilt from the same pings, at the corrected places."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from assistloc_host.agent.config import BrokerConfig
from assistloc_host.agent.core import RobotAgent
from assistloc_host.agent.shell import AgentShell
from assistloc_host.ranging.error_map import RangeErrorMap
from assistloc_host.sim.lidar_model import RPLidarA1Model
from fleet_fixtures import free_port
from test_agent_core import _ready
from test_agent_reference import ROOM, drive_lead

SLIDE = 0.2  # m: how far ahead along x the lead's online pose is of where it truly is


def _lead(optimised: bool = True) -> tuple[RobotAgent, object]:
    agent, wheels = _ready(role="lead", pose=(0.0, 0.0, 0.0))
    cfg = dataclasses.replace(agent.cfg, fingerprint=dataclasses.replace(agent.cfg.fingerprint,
                                                                         reference_optimised=optimised))
    agent = RobotAgent(cfg)
    return agent, wheels


def _drive(agent: RobotAgent, wheels, slide: float, seconds: float = 16.0) -> None:
    """Drive +x in ROOM with exact ranges heard at the robot's true place, `slide` m behind (along x) the place its
    odometry and lidar put it: the SLAM's online pose (and the reference fused from it) is `slide` ahead of the
    truth. The reference check is left out (it would see the slide against the range filters)."""
    agent.reference_check = None
    lidar = RPLidarA1Model(ROOM, np.random.default_rng(3))
    agent.set_goals([(2.5, 0.0)])
    ox, oy = agent.cfg.receiver_xy

    def receiver() -> tuple[float, float]:
        c, s = math.cos(wheels.yaw), math.sin(wheels.yaw)
        return wheels.x - slide + c * ox - s * oy, wheels.y + s * ox + c * oy
    for _ in drive_lead(agent, wheels, lidar, int(seconds * 100), receiver, agent.window.speed_of_sound):
        pass


def _cells(emap: RangeErrorMap) -> dict:
    """Every cell's sums but its version (a rebuilt cell is newer)."""
    return {(b, k): c.as_tuple()[:5] + c.as_tuple()[6:] for b, cells in emap.cells.items() for k, c in cells.items()}


def _errors(emap: RangeErrorMap) -> np.ndarray:
    return np.array([c.mean for cells in emap.cells.values() for c in cells.values()])


def test_a_closure_that_takes_the_slide_out_of_the_graph_moves_the_maps_cells_to_the_corrected_places():
    agent, wheels = _lead()
    _drive(agent, wheels, SLIDE)
    online = _cells(agent.range_map)
    slid = _errors(agent.range_map)
    assert len(online) > 10 and np.sqrt(np.mean(slid ** 2)) > 0.05  # the slide, projected on the ranges
    # the closure: every keyframe's node moved back by the slide, as an applied solve would
    for node in agent.slam.graph.nodes:
        node[0] -= SLIDE
    n = agent.place_on_optimised_trajectory()
    assert n == sum(c.n for cells in agent.range_map.cells.values() for c in cells.values()) + \
        agent.range_map.rejected
    corrected = _errors(agent.range_map)
    # back to the error of the fused reference's own lag here (0.026 m with no slide at all), from 0.087 m
    assert np.sqrt(np.mean(corrected ** 2)) < 0.5 * np.sqrt(np.mean(slid ** 2))
    # one cell (0.2 m) back along x: the cells the same pings fill on the corrected places
    back = {(b, (k[0] - 1, k[1])) for b, k in online}
    now = set(_cells(agent.range_map))
    assert len(now & back) >= 0.8 * len(now)


def test_an_unmoved_graph_rebuilds_the_same_cells_and_a_second_rebuild_counts_no_ping_twice():
    agent, wheels = _lead()
    _drive(agent, wheels, 0.0, seconds=10.0)
    before, rejected = _cells(agent.range_map), agent.range_map.rejected
    assert before
    for _ in range(2):
        agent.place_on_optimised_trajectory()
        assert _cells(agent.range_map) == before  # to the bit: same pings, same order, same places
        assert agent.range_map.rejected == rejected


def test_off_by_default_the_map_keeps_the_online_places():
    agent, wheels = _lead(optimised=False)
    _drive(agent, wheels, SLIDE, seconds=10.0)
    before = _cells(agent.range_map)
    for node in agent.slam.graph.nodes:
        node[0] -= SLIDE
    assert agent.place_on_optimised_trajectory() == 0
    assert _cells(agent.range_map) == before


@pytest.mark.broker
def test_a_deployed_lead_refuses_the_option_it_cannot_carry_out(tmp_path):
    agent, _ = _lead()
    cfg = dataclasses.replace(agent.cfg, device=str(tmp_path / "no-board"), fingerprint_db=str(tmp_path / "f.sqlite"),
                              broker=BrokerConfig(url=f"embedded://127.0.0.1:{free_port()}"))
    with pytest.raises(ValueError, match="reference_optimised"):
        AgentShell(cfg)
