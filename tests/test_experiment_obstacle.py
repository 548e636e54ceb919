"""The lead stops for a box its lidar sees on its path, before touching it (issue 8, acceptance 3)."""

import tomllib

import numpy as np
import pytest

from assistloc_host.experiment.lockstep import LockstepExperiment
from assistloc_host.sim.scenario import parse_scenario

pytestmark = [pytest.mark.emulator]

HALL = """
name = "box-on-path"
[run]
seed = 4
[world]
segments = [
  { points = [[-3.0, -2.0], [5.0, -2.0]], height = 2.5 },
  { points = [[5.0, -2.0], [5.0, 2.0]], height = 2.5 },
  { points = [[5.0, 2.0], [-3.0, 2.0]], height = 2.5 },
  { points = [[-3.0, 2.0], [-3.0, -2.0]], height = 2.5 },
]
boxes = [ { center = [1.5, 0.0], size = [0.4, 0.6], height = 0.3, kind = "box" } ]
[got]
sigma = 0.02
[[beacons]]
id = 1
position = [-2.5, -1.5, 3.0]
[[beacons]]
id = 2
position = [4.5, -1.5, 3.0]
[[beacons]]
id = 3
position = [4.5, 1.5, 3.0]
[[beacons]]
id = 4
position = [-2.5, 1.5, 3.0]
[[robots]]
id = "lead"
role = "lead"
sensors = ["encoders", "magnetometer", "got", "lidar"]
start = [-1.5, 0.0, 0.0]
[robots.route]
waypoints = [[4.0, 0.0]]
"""
BOX_FRONT = 1.5 - 0.2


def test_lead_stops_before_a_box_on_its_path(tmp_path):
    scenario = parse_scenario(tomllib.loads(HALL), tmp_path / "hall.toml")
    with LockstepExperiment(scenario, tmp_path, max_sim_s=80.0) as exp:
        result = exp.run()
        truth = result.truth["lead"]
        nav = exp.runs["lead"].agent.navigator
        assert nav.progress.state == "blocked" and "safety" in nav.progress.error
        assert not exp.sim.truth.collisions.get("lead")
    # It drove up to the box and stayed clear of it: the front of its 0.15 m disc short of the box's face.
    x_final = truth[-1, 1]
    assert x_final > 0.0, "it should have driven most of the way"
    assert x_final + 0.15 < BOX_FRONT
    # Standing still at the end, not creeping.
    last = truth[truth[:, 0] > truth[-1, 0] - 5.0]
    assert np.ptp(last[:, 1]) < 0.01
    assert any("did not finish" in n for n in result.notes)
