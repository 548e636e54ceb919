"""A client (no lidar) drives into a box it cannot see: the progress watchdog fails its route and the run's notes
say where it stood (issue 14: warehouse-long's clients stood for their whole shift and nothing noticed)."""

import re
import tomllib

import pytest

from assistloc_host.experiment.lockstep import LockstepExperiment
from assistloc_host.sim.scenario import parse_scenario
from test_experiment_obstacle import HALL

pytestmark = [pytest.mark.emulator]

CLIENT_HALL = HALL.replace('name = "box-on-path"', 'name = "box-on-client-path"').replace(
    'role = "lead"\nsensors = ["encoders", "magnetometer", "got", "lidar"]',
    'role = "client"\nsensors = ["encoders", "magnetometer", "got"]').replace('id = "lead"', 'id = "client"')


def test_client_pushing_into_a_box_fails_its_route_with_the_note(tmp_path):
    scenario = parse_scenario(tomllib.loads(CLIENT_HALL), tmp_path / "hall.toml")
    assert [r.role for r in scenario.robots] == ["client"]
    with LockstepExperiment(scenario, tmp_path, max_sim_s=120.0) as exp:
        result = exp.run()
        run = exp.runs["client"]
        collisions = exp.sim.truth.collisions.get("client", [])
    assert collisions, "the client should have touched the box it cannot see"
    assert run.agent.navigator.progress.state == "failed"
    note = next(n for n in result.notes if n.startswith("robot client made no progress for"))
    m = re.match(r"robot client made no progress for (\d+) s at \((-?[\d.]+), (-?[\d.]+)\)", note)
    assert m, note
    # reported where the estimate stood, next to the box's face (x = 1.3 minus the 0.15 m disc), and soon:
    # the route ended within 30 s (the experiment's BLOCKED_GIVE_UP_S) of the first contact
    assert abs(float(m.group(2)) - (1.3 - 0.15)) < 0.3 and abs(float(m.group(3))) < 0.3
    assert run.t_end - collisions[0][0] <= 30.0
    assert result.truth["client"][-1, 1] < 1.3
