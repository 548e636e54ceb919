"""Recording a lockstep run of thesis-maze to MCAP and replaying it offline (issue 8, acceptance 4)."""

import argparse
import base64
import dataclasses
import json
import sqlite3

import jsonschema
import numpy as np
import pytest

from assistloc_host.commands import replay as replay_cmd
from assistloc_host.experiment import recording as R
from assistloc_host.experiment.lockstep import LockstepExperiment
from assistloc_host.experiment.recording import ExperimentRecorder
from assistloc_host.experiment.replay import ReplayError, replay
from assistloc_host.link.codec import StreamDecoder
from assistloc_host.nav.occupancy import OccupancyMap
from assistloc_host.nav.occupancy_codec import decode_occupancy, encode_occupancy
from assistloc_host.record import Recorder, iter_messages, metadata, topics
from assistloc_host.record import schemas as S
from assistloc_host.sim.scenario import load_scenario

pytestmark = [pytest.mark.emulator, pytest.mark.broker, pytest.mark.slow]

MAX_SIM_S = 45.0  # the client's agent starts once the map is shared (~21 s), calibrates for ~16 s, drives


def short_lead_route(scenario):
    """The lead drives one short leg, so within the run it shares its fingerprint map and the client drives."""
    robots = tuple(dataclasses.replace(r, route=dataclasses.replace(r.route, waypoints=((0.2, 0.0),)))
                   if r.role == "lead" else r for r in scenario.robots)
    return dataclasses.replace(scenario, robots=robots)


class TappedDecoder(StreamDecoder):
    """The link's decoder, keeping every byte that came off the port."""

    def __init__(self):
        super().__init__()
        self.stream = bytearray()

    def feed(self, data, t_host=None):
        self.stream += data
        return super().feed(data, t_host)


class KeepingRecorder(ExperimentRecorder):
    """Also keeps each delivered message as the agent got it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.delivered = {}

    def device(self, robot_id, t, msg):
        self.delivered.setdefault(robot_id, []).append((msg.name, msg.seq, dict(msg.fields)))
        super().device(robot_id, t, msg)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    path = out / "run.mcap"
    scenario = short_lead_route(load_scenario("thesis-maze"))
    with KeepingRecorder(path, scenario.name, None) as rec:
        with LockstepExperiment(scenario, out / "work", max_sim_s=MAX_SIM_S, recorder=rec) as exp:
            taps = {}
            for rid, r in exp.runs.items():
                taps[rid] = r.link.session._decoder = TappedDecoder()  # white box: the bytes as read from the pty
            exp.run()
    return path, rec.delivered, {rid: bytes(t.stream) for rid, t in taps.items()}


@pytest.fixture(scope="module")
def replayed(run):
    return replay(run[0])


def test_replay_reproduces_every_client_estimate_within_1_mm(run, replayed):
    client = replayed.robots["client"]
    assert client.role == "client"
    filters = ("odom_mag", "odom_mag_got", "odom_mag_patched")
    for variant in (*filters, "got_raw", "got_patched"):
        d = client.estimates[variant]
        assert d.compared >= (50 if variant in filters else 20), variant
        assert d.unmatched == 0, variant
        assert d.max_position <= 0.001, variant
        assert d.max_yaw <= 1e-6, variant
    assert replayed.reproduced()
    assert replayed.tiles_applied >= 1  # the client drove on the lead's shared map
    for rid, r in replayed.robots.items():  # each client planned on the lead's occupancy map, the lead on none
        assert (r.maps, r.maps_refused) == ((1, 0) if r.role == "client" else (0, 0)), rid
    assert replayed.robots["lead"].scans > 50  # SLAM re-ran on the recorded revolutions
    assert replayed.worst("lead") <= 0.001
    for r in replayed.robots.values():
        assert r.frames > 1000 and r.frames_dropped == 0
        assert r.commands > 100 and r.max_command_diff == 0.0
    assert replayed.events == int(metadata(run[0])[R.RUN_METADATA]["events"])
    assert replayed.notes == []


def test_recorded_frames_are_the_bytes_off_the_wire_and_decode_to_the_same_messages(run):
    path, delivered, streams = run
    for rid, messages in delivered.items():
        frames = [S.raw_frame_bytes(m.data) for m in iter_messages(path, [R.device_topic(rid)], file_order=True)]
        wire = [b"\x00" + chunk + b"\x00" for chunk in streams[rid].split(b"\x00")[:-1] if chunk]
        assert len(frames) == len(messages) > 1000
        # every frame the port delivered from the moment the agent listened, byte for byte, in order
        starts = [k for k, f in enumerate(wire) if f == frames[0]]
        assert any(wire[k:k + len(frames)] == frames for k in starts)
        decoder = StreamDecoder()
        back = [m for f in frames for m in decoder.feed(f)]
        assert [(m.name, m.seq, m.fields) for m in back] == messages
        assert decoder.rejected == 0


def test_events_are_numbered_in_processing_order_and_time_alone_does_not_order_them(run):
    events = [m for m in iter_messages(run[0], file_order=True) if "seq" in m.data]
    assert [m.data["seq"] for m in events] == list(range(len(events)))
    ties = [(a.topic, b.topic) for a, b in zip(events, events[1:]) if a.data["t"] == b.data["t"] and a.topic != b.topic]
    assert len(ties) > 1000
    # within one step a robot's device messages come before its wheel command, whose name sorts first
    assert (R.device_topic("lead"), R.control_topic("lead")) in ties
    assert R.control_topic("lead") < R.device_topic("lead")
    tiles = next(k for k, m in enumerate(events) if m.topic == R.TILES_TOPIC)
    assert events[tiles + 1].data["t"] == events[tiles].data["t"]  # shared mid-step: the step goes on after it


def test_every_topic_matches_its_json_schema(run):
    path = run[0]
    names = topics(path)
    assert names[R.device_topic("lead")] == "assistloc.RawFrame"
    assert names[R.estimate_topic("client", "odom_mag_patched")] == "foxglove.PoseInFrame"
    assert names[R.TILES_TOPIC] == "assistloc.FingerprintTiles"
    assert names[R.received_occupancy_topic("client")] == "assistloc.OccupancyMessage"
    assert names[R.truth_topic("client")] == "foxglove.PoseInFrame"
    assert names[R.scan_topic("lead")] == "foxglove.LaserScan"
    checked = {}
    for m in iter_messages(path):
        if checked.get(m.topic, 0) < 20:
            jsonschema.validate(m.data, S.SCHEMAS[names[m.topic]])
            checked[m.topic] = checked.get(m.topic, 0) + 1
    assert set(checked) == set(names)
    est = next(iter_messages(path, [R.estimate_topic("client", "odom_mag_patched")]))
    assert len(est.data["covariance"]) == 9 and est.data["covariance"][0] > 0
    run_meta = metadata(path)[R.RUN_METADATA]
    assert run_meta["scenario"] == "thesis-maze"
    # Every robot of the scenario (thesis-maze has the thesis' second client since issue 11).
    assert json.loads(run_meta["roles"]) == {"lead": "lead", "client": "client", "client2": "client"}


def rewrite(src, dst, change):
    """Copy a recording message by message, letting change(topic, data) alter the data."""
    schemas = topics(src)
    with Recorder(dst) as rec:
        for name, values in metadata(src).items():
            rec.add_metadata(name, values)
        for m in iter_messages(src, file_order=True):
            data = m.data
            change(m.topic, data)
            rec.write(m.topic, m.t, data, schemas[m.topic])


def test_each_client_s_occupancy_map_is_recorded_as_it_travelled(run):
    path = run[0]
    with sqlite3.connect(path.parent / "work" / "occupancy-lead.sqlite") as db:  # white box: what the lead shared
        version, payload = db.execute("SELECT version, payload FROM occupancy").fetchone()
    for rid in ("client", "client2"):
        got = list(iter_messages(path, [R.received_occupancy_topic(rid)], file_order=True))
        assert len(got) == 1, rid
        assert got[0].data["version"] == version
        assert base64.b64decode(got[0].data["data"]) == payload  # the codec's bytes
    assert not list(iter_messages(path, [R.received_occupancy_topic("lead")]))
    events = [m for m in iter_messages(path, file_order=True) if "seq" in m.data]
    k = next(k for k, m in enumerate(events) if m.topic == R.received_occupancy_topic("client"))
    # handed over after the lead's range-error map was installed (use_map refits its prior) and before the tiles
    assert any(m.topic == R.RANGE_CELLS_TOPIC for m in events[:k])
    assert any(m.topic == R.TILES_TOPIC for m in events[k:])


def test_the_recorded_occupancy_map_is_what_the_replayed_client_plans_on(run, tmp_path):
    """client's message damaged: counted, noted, not handed over; client2's replaced by a valid map of the same
    version with every cell occupied: handed over, and client2 no longer drives as recorded."""
    topic, topic2 = R.received_occupancy_topic("client"), R.received_occupancy_topic("client2")

    def damage(t, data):
        raw = base64.b64decode(data.get("data", ""))
        if t == topic:
            raw = bytearray(raw)
            raw[len(raw) // 2] ^= 0x55
        elif t == topic2:
            omap = decode_occupancy(raw).map
            raw = encode_occupancy(OccupancyMap.from_occupied(np.ones(omap.shape, bool), omap.resolution,
                                                              omap.origin), data["version"])
        else:
            return
        data["data"] = base64.b64encode(bytes(raw)).decode("ascii")

    bad = tmp_path / "maps.mcap"
    rewrite(run[0], bad, damage)
    result = replay(bad)
    client, client2 = result.robots["client"], result.robots["client2"]
    assert (client.maps, client.maps_refused) == (0, 1)
    assert [n for n in result.notes if "occupancy map message refused" in n and topic in n and "checksum mismatch" in n]
    assert (client2.maps, client2.maps_refused) == (1, 0)
    assert client2.max_command_diff > 0.1  # rad/s: it planned on the walled-in map it was handed
    assert result.robots["lead"].max_command_diff == 0.0


def test_a_client_estimate_off_by_2_mm_is_caught(run, tmp_path, capsys):
    topic = R.estimate_topic("client", "odom_mag_patched")
    state = {"n": 0}

    def shift(t, data):
        if t == topic:
            state["n"] += 1
            if state["n"] == 50:
                data["pose"]["position"]["x"] += 0.002

    bad = tmp_path / "shifted.mcap"
    rewrite(run[0], bad, shift)
    args = argparse.Namespace(file=str(bad), json=str(tmp_path / "r.json"), scenario=None, tolerance=None,
                              allow_config_change=False)
    assert replay_cmd.run(args) == 1
    out = json.loads((tmp_path / "r.json").read_text())
    client = out["robots"]["client"]["estimates"]
    assert client["odom_mag_patched"]["max_position"] == pytest.approx(0.002, abs=1e-9)
    assert client["odom_mag"]["max_position"] <= 0.001
    assert out["reproduced"] is False
    assert "NOT reproduced" in capsys.readouterr().out


def test_truncated_corrupted_and_foreign_files_give_a_clear_error(run, tmp_path, capsys):
    data = run[0].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(ReplayError, match="incomplete recording.*without the MCAP footer"):
        replay(tmp_path / "cut.mcap")
    flipped = bytearray(data)
    for i in range(len(data) // 2, len(data) // 2 + 64):
        flipped[i] ^= 0xFF
    (tmp_path / "flipped.mcap").write_bytes(bytes(flipped))
    with pytest.raises(ReplayError, match="damaged recording"):
        replay(tmp_path / "flipped.mcap")
    (tmp_path / "text.mcap").write_text("not a recording\n" * 10)
    with pytest.raises(ReplayError, match="not an MCAP recording"):
        replay(tmp_path / "text.mcap")
    with pytest.raises(ReplayError, match="cannot read"):
        replay(tmp_path / "missing.mcap")
    other = tmp_path / "other.mcap"
    with Recorder(other) as rec:
        rec.write("/x", 0.0, {"a": 1})
    with pytest.raises(ReplayError, match="not an experiment recording"):
        replay(other)
    args = argparse.Namespace(file=str(tmp_path / "cut.mcap"), json=None, scenario=None, tolerance=None,
                              allow_config_change=False)
    assert replay_cmd.run(args) == 2
    err = capsys.readouterr().err
    assert "incomplete recording" in err and "Traceback" not in err


def test_a_changed_agent_configuration_is_refused_by_name(run):
    scenario = load_scenario("thesis-maze")
    gate = (scenario.got.range_gate[0], scenario.got.range_gate[1] + 1.0)
    changed = dataclasses.replace(scenario, got=dataclasses.replace(scenario.got, range_gate=gate))
    with pytest.raises(ReplayError, match=r"agent configuration differs .*\['range_gate'\]"):
        replay(run[0], changed)


def test_a_damaged_frame_inside_a_good_file_is_counted_and_dropped(run, tmp_path):
    topic = R.device_topic("lead")
    state = {"n": 0}

    def damage(t, data):
        if t == topic:
            state["n"] += 1
            if state["n"] == 3000:
                frame = bytearray(S.raw_frame_bytes(data))
                frame[len(frame) // 2] ^= 0x55
                data["data"] = S.raw_frame(0.0, bytes(frame), "x")["data"]

    bad = tmp_path / "frame.mcap"
    rewrite(run[0], bad, damage)
    result = replay(bad)
    lead = result.robots["lead"]
    assert lead.frames_dropped == 1 and sum(lead.decoder.values()) == 1
    assert result.reproduced()  # the lead lost one message; the client's inputs are untouched


def test_cli_prints_the_table_and_exits_0_on_a_faithful_replay(run, tmp_path, capsys):
    args = argparse.Namespace(file=str(run[0]), json=str(tmp_path / "ok.json"), scenario="thesis-maze",
                              tolerance=None, allow_config_change=False)
    assert replay_cmd.run(args) == 0
    out = capsys.readouterr().out
    assert "client estimates reproduced within 1 mm" in out
    assert "odom_mag_patched" in out and "lidar revolutions" in out
    report = json.loads((tmp_path / "ok.json").read_text())
    assert report["reproduced"] is True and report["tolerance"] == 0.001
    assert report["robots"]["client"]["estimates"]["odom_mag_patched"]["max_position"] <= 0.001
