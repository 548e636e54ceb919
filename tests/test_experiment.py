"""The main job end to end: the thesis experiment (lead + client) and the AAU lab run in the simulator, through
the emulated boards, the real links, lidar driver, SLAM, fingerprint sharing over MQTT and the estimators,
checked against ground truth with the thresholds of issues 7 and 8.

The thresholds were set for the benign worlds before issue 11, so these run on those worlds reproduced
(tests/old_worlds.py: every honest error source off, the old hand-picked values back); the honest defaults are
measured by bench/worlds.py, and the estimators are tuned for them by a later issue."""

import pytest

from assistloc_host.experiment.lockstep import LockstepExperiment
from assistloc_host.report.experiment_report import (holes_in_covered_area, interference_zone_mask, robot_metrics,
                                                     zone_error)
from old_worlds import old_world

pytestmark = [pytest.mark.emulator, pytest.mark.slow]


def run(name, tmp_path_factory):
    scenario = old_world(name)
    with LockstepExperiment(scenario, tmp_path_factory.mktemp(name)) as exp:
        result = exp.run()
    return scenario, result, robot_metrics(result)


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    return run("thesis-maze", tmp_path_factory)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    return run("aau-lab", tmp_path_factory)


def test_both_robots_finish_their_routes_without_collision(maze):
    _, result, _ = maze
    assert result.notes == []
    for rid, r in result.robots.items():
        assert r.t_start is not None and r.t_end > r.t_start, rid
        assert r.agent.navigator.progress.state == "done", rid
    assert result.fingerprint_version > 0


def test_client_with_patched_got_is_within_5_cm(maze):
    _, _, m = maze
    c = m["client"]["odom_mag_patched"]
    assert c.rmse <= 0.05 and c.std_x <= 0.05 and c.std_y <= 0.05, c


def test_lead_slam_fused_is_within_3_cm(maze):
    _, _, m = maze
    assert m["lead"]["slam_fused"].rmse <= 0.03, m["lead"]["slam_fused"]


def test_every_patched_variant_beats_its_raw_counterpart(maze):
    _, _, m = maze
    assert m["client"]["odom_mag_patched"].rmse < m["client"]["odom_mag_got"].rmse
    for robot in ("lead", "client"):
        assert m[robot]["got_patched"].rmse < m[robot]["got_raw"].rmse, robot


def test_patching_removes_most_of_the_client_got_error(maze):
    scenario, result, _ = maze
    z = zone_error(result, interference_zone_mask(scenario))
    assert z["zone_fixes"] >= 10
    assert z["got_patched_zone_mean_err"] <= 0.3 * z["got_raw_zone_mean_err"], z
    assert z["got_patched_mean_err"] <= 0.5 * z["got_raw_mean_err"], z
    # The thesis' way (tolerance, exact cells) does not get there on the same samples.
    assert z["got_thesis_patched_mean_err"] > z["got_patched_mean_err"], z


def test_no_client_fix_finds_a_hole_where_the_lead_drove(maze):
    _, result, _ = maze
    holes, total = holes_in_covered_area(result)
    assert total > 100 and holes == 0


def test_client_range_error_map_is_the_leads_replicated_over_mqtt(maze):
    _, result, _ = maze
    lead, client = result.robots["lead"].agent.range_map, result.robots["client"].agent.range_map
    shared = client.version                 # the lead's version when it shared (it may record a little more)
    assert shared > 0 and client.hyper      # the prior was fitted to what arrived

    def cells(emap):
        return {(b, k): c.as_tuple() for b, cs in emap.cells.items() for k, c in cs.items()
                if lead.cells[b][k].version <= shared}

    assert len(cells(client)) > 100 and cells(client) == cells(lead)


def test_clients_plan_on_the_leads_occupancy_map_shared_over_mqtt(maze):
    _, result, _ = maze
    lead = result.robots["lead"].agent.occupancy_map()
    clients = [r for r in result.robots.values() if r.cfg.role == "client"]
    assert clients
    for run in clients:
        costmap = run.agent.navigator.costmap
        assert costmap is not None, run.cfg.id            # not the straight legs
        got = costmap.occupancy
        assert got.shape == lead.shape and got.origin == lead.origin
        assert (got.data == 100).sum() > 500                # the maze's walls
        assert (got.data != lead.data).mean() < 0.01        # the lead's map (it parks and stops its lidar)


def test_aau_lab_lead_fused_with_got_after_five_laps(lab):
    _, result, m = lab
    assert result.notes == []
    f = m["lead"]["slam_fused"]
    assert f.loop_err_x <= 0.05 and f.loop_err_y <= 0.05, f
    assert f.std_x <= 0.05 and f.std_y <= 0.05, f
