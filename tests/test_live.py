"""The live view: `assistloc sim --live` watched by a Foxglove WebSocket client written from the protocol spec.

The client (tests/foxglove_ws_client.py, on `websockets`) subscribes to every channel the server advertises,
decodes each message against the schema that came with its channel, and the content is checked against the run:
the estimates against the MCAP recording of the same run, ground truth, the SLAM map against the map_server
files the run wrote. A viewer that stops reading must neither slow the run nor keep the command from exiting.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import jsonschema
import numpy as np
import pytest
import yaml

import foxglove_ws_client as C
from assistloc_host.live.server import LiveError, LiveServer, parse_address
from assistloc_host.maps.map_server import FREE_THRESH, OCCUPIED_THRESH, read_map
from assistloc_host.record import iter_messages
from assistloc_host.record.catalog import TOPICS
from assistloc_host.sim.scenario import load_scenario

ASSISTLOC = str(Path(sys.executable).with_name("assistloc"))
URL = re.compile(r"live: Foxglove can connect to (ws://\S+)")
SUMMARY = re.compile(r"live ws://\S+: (\d+) messages published, (\d+) dropped in the queue, (\d+) viewer outbox "
                     r"overflows, (\d+) errors")
WALL = re.compile(r"sim ([\d.]+) s in ([\d.]+) s wall, ([\d.]+) s CPU")


class Run(NamedTuple):
    out: str
    session: C.Session
    exited_s: float  # wall seconds from the viewer's start to the command's exit
    closing_s: float  # wall seconds from the run's last line ("sim ... s wall") to the exit


async def _run_sim(args: list[str], viewer: dict | None, command: str = "sim") -> Run:
    """Run `assistloc sim ARGS`; with viewer (kwargs of foxglove_ws_client.watch), watch it from its URL."""
    proc = await asyncio.create_subprocess_exec(ASSISTLOC, command, *args, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    session, task, err_head = C.Session(), None, b""
    if viewer is not None:
        while True:  # the URL is the first thing the command prints once the server listens
            line = await asyncio.wait_for(proc.stderr.readline(), 60)
            err_head += line
            assert line, f"no live URL on stderr: {err_head!r}"
            m = URL.search(line.decode())
            if m:
                break
        task = asyncio.create_task(C.watch(m.group(1), session, until_closed_s=600, **viewer))
    t0 = time.monotonic()
    lines: list[tuple[float, str]] = []

    async def read_stdout() -> None:
        while line := await proc.stdout.readline():
            lines.append((time.monotonic(), line.decode()))

    _, err = await asyncio.wait_for(asyncio.gather(read_stdout(), proc.stderr.read()), 900)
    await proc.wait()
    exited = time.monotonic()
    run_end = next((t for t, line in lines if WALL.search(line)), exited)
    if task is not None:
        if viewer.get("stop_reading_after") is not None:
            task.cancel()
        try:
            await asyncio.wait_for(task, 30)
        except asyncio.CancelledError:
            pass
    assert proc.returncode == 0, (err_head + err).decode()[-3000:]
    return Run("".join(line for _, line in lines), session, exited - t0, exited - run_end)


def _strip(msg: dict) -> dict:
    return {k: v for k, v in msg.items() if k not in ("t", "seq")}


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    out = tmp_path_factory.mktemp("live")
    run = asyncio.run(_run_sim(
        ["--scenario", "thesis-maze", "--max-sim-s", "30", "--live", "127.0.0.1:0", "--quiet",
         "--record", str(out / "run.mcap"), "--out", str(out)], viewer={}))
    return out, run.out, run.session


def _decoded(session: C.Session) -> dict[str, list[tuple[int, dict]]]:
    """topic -> [(log time ns, message)], every message validated against its channel's advertised schema."""
    by_topic: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    validators = {}
    for ch in session.channels.values():
        schema = json.loads(ch.schema)
        validators[ch.topic] = jsonschema.validators.validator_for(schema)(schema)
    for m in session.messages:
        msg = json.loads(m.payload)
        validators[m.topic].validate(msg)
        by_topic[m.topic].append((m.log_time_ns, msg))
    return by_topic


def test_every_channel_is_json_with_its_schema_and_every_message_decodes_against_it(watched):
    out, stdout, session = watched
    assert session.server_info is not None and session.unknown_binary == 0
    channels = list(session.channels.values())
    assert all(ch.encoding == "json" and ch.schema_encoding == "jsonschema" for ch in channels)
    by_topic = _decoded(session)
    # Each channel's schema is the catalog's (one definition for the recording and the live view).
    patterns = {re.sub(r"\\\{(robot|variant)\\\}", "[^/]+", re.escape(p)): t.schema for p, t in TOPICS.items()}
    for ch in channels:
        assert [s for p, s in patterns.items() if re.fullmatch(p, ch.topic)] == [ch.schema_name], ch.topic
    # The display topics all came: scene, transforms, map, scan, estimates, tracks, truth, log, VDA 5050, stats.
    for topic in ("/scene/world", "/scene/robots", "/tf", "/lead/map", "/lead/lidar/scan", "/lead/estimate/slam_fused",
                  "/lead/track/slam_fused", "/lead/truth", "/client/truth", "/log", "/lead/vda5050/state",
                  "/live/stats", "/lead/cmd_wheels", "/lead/fingerprint/grid"):
        assert by_topic.get(topic), f"nothing on {topic}; got {sorted(by_topic)}"
    # A stamped message's log time is its timestamp.
    for topic, msgs in by_topic.items():
        for ns, msg in msgs:
            if "timestamp" in msg:
                assert ns == msg["timestamp"]["sec"] * 10**9 + msg["timestamp"]["nsec"], topic
    # Nothing got lost silently: with the viewer keeping up, it got every message the server published.
    published, dropped, overflows, errors = map(int, SUMMARY.search(stdout).groups())
    assert errors == 0
    if dropped == 0 and overflows == 0:
        assert len(session.messages) == published


def test_the_live_estimates_are_the_recorded_ones(watched):
    out, _, session = watched
    live = _decoded(session)
    recorded: dict[str, dict[int, dict]] = defaultdict(dict)
    for m in iter_messages(out / "run.mcap"):
        if "/estimate/" in m.topic:
            recorded[m.topic][round(m.t * 1e9)] = _strip(m.data)
    assert {"/lead/estimate/slam_fused", "/lead/estimate/odom_mag", "/lead/estimate/slam", "/lead/estimate/got_raw"} \
        <= set(recorded)
    for topic, rec in recorded.items():
        got = dict(live.get(topic, []))
        assert got, f"no live messages on {topic}"
        first = min(got)
        window = [ns for ns in rec if ns >= first]
        # Each live pose is the recorded pose (same builder, same time), and the live view missed hardly any.
        matched = [ns for ns in window if ns in got]
        assert len(matched) >= 0.95 * len(window), (topic, len(matched), len(window))
        for ns in matched:
            assert got[ns] == rec[ns], topic


def test_live_ground_truth_and_scene_follow_the_simulated_robots(watched):
    out, _, session = watched
    live = _decoded(session)
    scenario = load_scenario("thesis-maze")
    for robot in (r.id for r in scenario.robots):
        truth = np.array([(m.t, m.data["pose"]["position"]["x"], m.data["pose"]["position"]["y"])
                          for m in iter_messages(out / "run.mcap", [f"/{robot}/truth"])])
        shown = [(ns / 1e9, m["pose"]["position"]["x"], m["pose"]["position"]["y"]) for ns, m in live[f"/{robot}/truth"]]
        assert len(shown) >= 10 * 25  # 10 Hz over most of the 30 s
        for t, x, y in shown:
            i = int(np.argmin(np.abs(truth[:, 0] - t)))
            assert abs(truth[i, 0] - t) <= 0.011
            assert math.hypot(truth[i, 1] - x, truth[i, 2] - y) < 0.01, (robot, t)
        # The robots scene draws each robot's body where its ground truth is.
        ns, scene = live["/scene/robots"][-1]
        body = next(e for e in scene["entities"] if e["id"] == f"{robot}/truth")
        x, y = body["cylinders"][0]["pose"]["position"]["x"], body["cylinders"][0]["pose"]["position"]["y"]
        i = int(np.argmin(np.abs(truth[:, 0] - ns / 1e9)))
        assert math.hypot(truth[i, 1] - x, truth[i, 2] - y) < 0.01
    world = live["/scene/world"][-1][1]
    beacons = next(e for e in world["entities"] if e["id"] == "beacons")
    assert sorted((round(s["pose"]["position"]["x"], 6), round(s["pose"]["position"]["y"], 6))
                  for s in beacons["spheres"]) == sorted((round(b.x, 6), round(b.y, 6)) for b in scenario.beacons)
    tf = live["/tf"][-1][1]["transforms"]
    assert {(f["parent_frame_id"], f["child_frame_id"]) for f in tf} == {
        ("map", "lead/odom"), ("lead/odom", "lead/base_link"), ("lead/base_link", "lead/laser")}


def test_the_map_grid_is_the_slam_map(watched):
    out, _, session = watched
    ns, grid = _decoded(session)["/lead/map"][-1]
    m = read_map(out / "map-lead.yaml")
    meta = yaml.safe_load((out / "map-lead.yaml").read_text())
    rows, cols = m.probability.shape
    assert grid["column_count"] == cols and len(grid["data"]) > 0
    assert grid["fields"] == [{"name": "occupancy", "offset": 0, "type": 7}]  # FLOAT32
    data = np.frombuffer(base64.b64decode(grid["data"]), "<f4")
    assert grid["cell_stride"] == 4 and grid["row_stride"] == 4 * cols and data.size == rows * cols
    assert grid["cell_size"] == {"x": meta["resolution"], "y": meta["resolution"]}
    assert [grid["pose"]["position"]["x"], grid["pose"]["position"]["y"]] == pytest.approx(meta["origin"][:2])
    # Occupied in the map file is occupied in the grid (both read with row 0 at the origin), and so for free.
    cells = data.reshape(rows, cols)
    occupied, free = m.occupied(), m.free()
    assert occupied.sum() > 50 and free.sum() > 500
    assert np.all(cells[occupied] > OCCUPIED_THRESH) and np.all(cells[free] < FREE_THRESH)
    unknown = ~occupied & ~free
    assert np.isnan(cells[unknown]).sum() > 100
    seen = cells[unknown & ~np.isnan(cells)]
    assert np.all((seen >= FREE_THRESH) & (seen <= OCCUPIED_THRESH))
    # The recording ends with the same map (one builder for both), and records the frames the scan needs.
    recorded = [m.data for m in iter_messages(out / "run.mcap", ["/lead/map"])]
    assert len(recorded) == 1
    assert {k: v for k, v in recorded[0].items() if k != "timestamp"} == {k: v for k, v in grid.items()
                                                                            if k != "timestamp"}
    tf = [m.data for m in iter_messages(out / "run.mcap", ["/tf"])]
    assert len(tf) > 100 and {f["child_frame_id"] for f in tf[-1]["transforms"]} == {
        "lead/odom", "lead/base_link", "lead/laser"}


def test_events_and_vda5050_state_are_shown(watched):
    _, _, session = watched
    live = _decoded(session)
    lines = [m["message"] for _, m in live["/log"]]
    assert any("lead: driving" in line for line in lines), lines
    ns, state = live["/lead/vda5050/state"][-1]
    assert state["serialNumber"] == "lead" and state["agvPosition"]["positionInitialized"] is True
    est = [m for t, m in live["/lead/estimate/slam_fused"] if t <= ns][-1]
    assert math.hypot(state["agvPosition"]["x"] - est["pose"]["position"]["x"],
                      state["agvPosition"]["y"] - est["pose"]["position"]["y"]) < 0.1


def test_simulate_live_shows_the_robots_following_their_routes(tmp_path):
    session = asyncio.run(_run_sim(
        ["--scenario", "thesis-maze", "--agents", "none", "--lockstep", "--duration", "20",
         "--truth", str(tmp_path), "--live", "127.0.0.1:0"], viewer={}, command="simulate")).session
    live = _decoded(session)
    rows = np.genfromtxt(tmp_path / "poses.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    for robot in ("lead", "client"):
        mine = rows[rows["robot"] == robot]
        shown = [(ns / 1e9, m["pose"]["position"]["x"], m["pose"]["position"]["y"]) for ns, m in live[f"/{robot}/truth"]]
        assert len(shown) >= 100  # 10 Hz over most of the 20 s (the viewer joins once the server is up)
        for t, x, y in shown:
            i = int(np.argmin(np.abs(mine["t"] - t)))
            assert abs(mine["t"][i] - t) <= 0.011
            assert math.hypot(mine["x"][i] - x, mine["y"][i] - y) < 0.01, (robot, t)
        assert math.dist(shown[0][1:], shown[-1][1:]) > 1.0  # it drove along its route
    assert live["/scene/world"] and live["/scene/robots"]


@pytest.mark.slow
def test_a_viewer_that_stops_reading_neither_slows_the_run_nor_holds_it_at_exit(tmp_path):
    """Against a viewer that reads everything, on the same command run at the same time (so that both see the same
    machine: run one after the other, the CPU time of one varied by 1.5x with what the other tests ran beside it):
    the run's CPU time as the command reports it (not its wall time, which the machine's other load sets) and the
    time from the run's end to the exit."""
    def args(out: str) -> list[str]:
        return ["--scenario", "thesis-maze", "--max-sim-s", "40", "--quiet", "--out", str(tmp_path / out),
                "--live", "127.0.0.1:0"]

    async def both() -> list[Run]:
        return await asyncio.gather(_run_sim(args("reading"), viewer={}),
                                    _run_sim(args("stalled"), viewer={"stop_reading_after": 20, "recv_buffer": 4096}))

    reading, stalled = asyncio.run(both())
    assert len(stalled.session.messages) == 20 and len(stalled.session.channels) > 20
    assert len(reading.session.messages) > 1000  # the reference viewer did get the run
    # Serving a viewer that stopped costs the run about what serving one that reads does (measured 11.8-11.9
    # against 12.3-13.2 CPU s over 40 sim s one after the other on a quiet machine: each outbox overflow is a log
    # record); a server that buffered, re-serialised or retried for it would burn far more.
    cpu = {name: float(WALL.search(run.out).group(3)) for name, run in (("reading", reading), ("stalled", stalled))}
    assert cpu["stalled"] <= 1.25 * cpu["reading"] + 1.0, cpu
    published, dropped, overflows, errors = map(int, SUMMARY.search(stalled.out).groups())
    assert overflows + dropped > 0 and published > 1000  # dropped, not waited for
    # Waiting for the stalled viewer would show as a run that ends late or never; the run's end to the exit
    # (closing the server, which must not wait for the viewer either) is a few seconds at most.
    assert stalled.closing_s < 8.0 and reading.closing_s < 8.0, (stalled.closing_s, reading.closing_s)


def test_the_queue_drops_the_oldest_and_never_makes_the_run_wait():
    release = threading.Event()
    with LiveServer("127.0.0.1", 0, queue_size=10) as server:
        server.advertise([("/x", "assistloc.Json")])
        session = C.Session()

        def view():
            asyncio.run(C.watch(server.url, session, until_closed_s=20))
        viewer = threading.Thread(target=view, daemon=True)
        viewer.start()
        deadline = time.monotonic() + 10
        while not server.wants("/x") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.wants("/x")
        # The publisher thread is held up by a message that takes long to build; the run goes on publishing.
        server.publish("/x", 0.0, lambda: release.wait(10) and {"i": -1}, "assistloc.Json")
        time.sleep(0.1)
        t0 = time.monotonic()
        for i in range(100):
            server.publish("/x", 1.0 + i, {"i": i}, "assistloc.Json")
        assert time.monotonic() - t0 < 0.5
        assert server.stats.dropped == 90
        release.set()
        server.close()
        viewer.join(20)
    got = [json.loads(m.payload)["i"] for m in session.messages]
    assert got == [-1] + list(range(90, 100))


@pytest.mark.parametrize("text, expected", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                            ("[::1]:8765", ("::1", 8765))])
def test_live_addresses(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["nonsense", "host:", "127.0.0.1:70000"])
def test_bad_live_addresses_are_refused_by_name(text):
    with pytest.raises(LiveError, match="--live"):
        parse_address(text)


def test_a_port_in_use_is_a_clear_error():
    with LiveServer("127.0.0.1", 0) as first:
        with pytest.raises(LiveError, match=f"cannot listen on 127.0.0.1:{first.port}"):
            LiveServer("127.0.0.1", first.port)


def test_every_topic_of_the_run_exists_before_the_server_listens(monkeypatch):
    """A channel made while a viewer connects can reach it before the server knows it: the viewer's subscription
    is refused as an unknown channel and it never gets that topic (seen once in CI: no /scene/robots at all)."""
    import argparse

    import foxglove

    from assistloc_host.commands._live import open_live
    from assistloc_host.live.sink import sink_topics

    scenario = load_scenario("thesis-maze")
    at_start: list[set[str]] = []
    real_start = foxglove.start_server

    def start_server(**kwargs):
        at_start.append(set(servers[-1]._channels) if servers else set())
        return real_start(**kwargs)

    servers: list[LiveServer] = []
    real_advertise = LiveServer.advertise

    def advertise(self, topics):
        if self not in servers:
            servers.append(self)
        real_advertise(self, topics)

    monkeypatch.setattr(foxglove, "start_server", start_server)
    monkeypatch.setattr(LiveServer, "advertise", advertise)
    live = open_live(argparse.Namespace(live="127.0.0.1:0"), scenario=scenario)
    try:
        session = C.Session()
        asyncio.run(C.watch(live.server.url, session, until_closed_s=1.0))
    finally:
        live.close()
    wanted = {topic for topic, _ in sink_topics(scenario)}
    assert len(wanted) > 30 and at_start == [wanted]
    assert {ch.topic for ch in session.channels.values()} == wanted and not session.statuses


def test_the_layout_names_only_topics_the_demo_advertises():
    from assistloc_host.live.sink import sink_topics

    layout = json.loads((Path(__file__).parent.parent / "tools/foxglove/assistloc-layout.json").read_text())
    advertised = dict(sink_topics(load_scenario("thesis-maze")))
    named = set()
    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            named |= set(cfg["topics"])
            assert cfg["followTf"] == "map"
        elif kind == "Plot":
            named |= {p["value"].split(".")[0] for p in cfg["paths"]}
        elif kind == "Log":
            named.add(cfg["topicToRender"])
        elif kind == "RawMessages":
            named.add(cfg["topicPath"])
    assert named and named <= set(advertised), sorted(named - set(advertised))
    # Every panel in the tree is configured, and every configured panel is in the tree.
    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    # The grids are coloured by fields the live view sends.
    assert layout["configById"]["3D!fleet"]["topics"]["/lead/map"]["colorField"] == "occupancy"
    assert layout["configById"]["3D!fleet"]["topics"]["/lead/fingerprint/grid"]["colorField"] == "err"


def test_a_failing_live_hook_is_counted_and_never_raised_into_the_run():
    from assistloc_host.live.sink import LiveSink

    with LiveServer("127.0.0.1", 0) as server:
        sink = LiveSink(server)
        sink.estimates("r1", 1.0, object())  # not an agent: the hook fails inside
        sink.scan("r1", 1.0, None)
        assert server.stats.errors == 1  # scan built nothing: no viewer wants it


def test_the_realtime_pacer_holds_sim_time_to_the_wall_clock():
    from assistloc_host.experiment.sinks import RealtimePacer

    now, slept = [100.0], []

    def sleep(s):
        slept.append(s)
        now[0] += s
    pacer = RealtimePacer(2.0, clock=lambda: now[0], sleep=sleep)
    pacer(0.0)
    now[0] += 0.1  # the step took 0.1 s of wall time
    pacer(1.0)  # 1 s of sim at 2x is 0.5 s of wall: wait the other 0.4 s
    assert slept == [pytest.approx(0.4)]
    now[0] += 2.0  # a slow step: behind the clock, no waiting
    pacer(2.0)
    assert len(slept) == 1
    with pytest.raises(ValueError, match="speed"):
        RealtimePacer(0.0)


def test_sim_realtime_is_not_faster_than_the_wall_clock(tmp_path):
    out = asyncio.run(_run_sim(["--scenario", "thesis-maze", "--max-sim-s", "4", "--realtime", "--quiet",
                                 "--out", str(tmp_path)], viewer=None)).out
    sim_s, wall_s, _ = map(float, WALL.search(out).groups())
    assert sim_s == 4.0 and wall_s >= 3.95


def test_a_bad_live_address_is_one_line_and_exit_2():
    import subprocess

    p = subprocess.run([ASSISTLOC, "sim", "--max-sim-s", "1", "--live", "nonsense"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip() == "assistloc sim: --live: expected [HOST:]PORT, got 'nonsense'"
