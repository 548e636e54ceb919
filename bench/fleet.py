#!/usr/bin/env python3
"""Fleet benchmark: correction lookup time, tile latency lead -> 20 clients over loopback MQTT, patching accuracy.

usage: PYTHONPATH=host:protocol .venv/bin/python bench/fleet.py [--json OUT] [--broker mosquitto|embedded]
Goals (issue 7): lookup_us <= 10, tile_latency_ms_p99 <= 200.
"""
from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "tools" / "mosquitto")]

from assistloc_host.fingerprint import FingerprintConfig, FingerprintMap, ThesisBaselineFingerprint  # noqa: E402
from assistloc_host.fingerprint.synthetic import (CLIENT_START, CLIENT_WAYPOINTS, FaultyBeaconWorld,  # noqa: E402
                                                  lawnmower, route)
from assistloc_host.fleet import (BrokerAddress, EmbeddedBroker, FingerprintReplica, ReplicaSubscriber,  # noqa: E402
                                  TilePublisher, fleet_rules)

FLEET = "bench"
CLIENTS = 20
USERS = {"lead": "lead-pw", **{f"r{i}": f"pw{i}" for i in range(1, CLIENTS + 1)}}


def filled_map(seed: int = 0, n: int = 20000) -> FingerprintMap:
    rng = np.random.default_rng(seed)
    fmap = FingerprintMap()
    cov = np.eye(2) * 4e-4
    for i in range(n):
        ref = rng.uniform(-4.0, 4.0, 2)
        fmap.add_sample(i * 0.08, ref - (0.2, -0.1) + rng.normal(0, 0.03, 2), ref, cov)
    return fmap


def bench_lookup(fmap: FingerprintMap, n: int = 200_000) -> dict:
    pts = np.random.default_rng(1).uniform(-4.0, 4.0, (n, 2)).tolist()
    for x, y in pts[:5000]:
        fmap.correction(x, y)                   # build the tile grids once, as after a tile update
    corr = fmap.correction
    t0 = time.perf_counter()
    for x, y in pts:
        corr(x, y)
    lookup = (time.perf_counter() - t0) / n * 1e6
    cov = np.eye(2) * 0.01
    t0 = time.perf_counter()
    for x, y in pts[:50_000]:
        fmap.patch((x, y), cov, (x, y))
    patch = (time.perf_counter() - t0) / 50_000 * 1e6
    t0 = time.perf_counter()
    for k in range(20):                         # one new sample, then the lookup that rebuilds its tiles
        fmap.add_sample(k, (1.0, 1.0), (1.2, 0.9), np.eye(2) * 4e-4)
        corr(1.0, 1.0)
    rebuild = (time.perf_counter() - t0) / 20 * 1e3
    return {"lookup_us": lookup, "patch_us": patch, "update_and_rebuild_ms": rebuild}


class Mosquitto:
    def __init__(self, workdir: Path) -> None:
        from mosquitto_setup import write_broker_files
        binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        self.port = free_port()
        conf = write_broker_files(workdir / "mosquitto", self.port, USERS, FLEET)
        self.proc = subprocess.Popen([binary, "-c", str(conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(5)


class Embedded:
    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.broker = EmbeddedBroker("127.0.0.1", self.port, USERS, fleet_rules(FLEET)).start()

    def stop(self) -> None:
        self.broker.stop()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_latency(kind: str, rounds: int) -> dict:
    """Time from the lead's publish of an updated tile to each of 20 clients having applied it."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        broker = (Mosquitto if kind == "mosquitto" else Embedded)(work)
        fmap = FingerprintMap()
        rng = np.random.default_rng(2)
        lead = TilePublisher(fmap, FLEET, BrokerAddress("127.0.0.1", broker.port, "lead", USERS["lead"]))
        arrivals: list[tuple[int, float]] = []
        lock = threading.Lock()

        def on_tile(key, received, replica):
            with lock:
                arrivals.append((replica.tile_version(key), received))

        replicas, subs = [], []
        for i in range(1, CLIENTS + 1):
            r = FingerprintReplica(work / f"r{i}.sqlite")
            replicas.append(r)
            subs.append(ReplicaSubscriber(r, FLEET, BrokerAddress("127.0.0.1", broker.port, f"r{i}",
                                                                  USERS[f"r{i}"]), f"r{i}",
                                          on_tile=lambda k, t, r=r: on_tile(k, t, r)))
        deadline = time.monotonic() + 10
        while not (lead.connected.is_set() and all(s.connected.is_set() for s in subs)):
            if time.monotonic() > deadline:
                raise RuntimeError("clients did not connect")
            time.sleep(0.02)
        sent: dict[int, float] = {}
        cov = np.eye(2) * 4e-4
        for k in range(rounds):
            for _ in range(20):                     # new samples in one 2 m tile
                ref = rng.uniform(0.0, 1.99, 2)
                fmap.add_sample(k, ref - (0.2, 0.1), ref, cov)
            version = fmap.version
            sent[version] = time.perf_counter()
            lead.publish_changed()
            time.sleep(0.05)
        time.sleep(1.0)
        for s in subs:
            s.close()
        lead.close()
        for r in replicas:
            r.close()
        broker.stop()
    lat = np.array([(t - sent[v]) * 1e3 for v, t in arrivals if v in sent])
    return {"tile_latency_ms_p50": float(np.percentile(lat, 50)), "tile_latency_ms_p99": float(np.percentile(lat, 99)),
            "tile_latency_ms_max": float(lat.max()), "tile_deliveries": int(len(lat)),
            "tile_deliveries_expected": rounds * CLIENTS, "broker": kind}


def bench_accuracy() -> dict:
    """Synthetic thesis-maze world (tests/test_fingerprint_accuracy.py): error reduction by patching."""
    rng = np.random.default_rng(7)
    world = FaultyBeaconWorld(range_noise=0.01)
    lead = route(lawnmower((-2.5, 6.5), (-4.5, 4.5), 0.4), 0.02)
    lead_got, lead_ref = world.fixes(lead, rng), lead + rng.normal(0, 0.02, lead.shape)
    client = route([CLIENT_START] + CLIENT_WAYPOINTS, 0.04)
    client_got = world.fixes(client, rng)
    prior = client + rng.normal(0, 0.1, client.shape)
    zone = world.in_zone(client)
    raw = np.linalg.norm(client_got - client, axis=1)
    out = {"raw_err_zone_m": float(raw[zone].mean()), "raw_err_route_m": float(raw.mean())}
    thesis = ThesisBaselineFingerprint()
    maps = {"ours": FingerprintMap(FingerprintConfig(key_by="reference")),
            "ours_got_keyed": FingerprintMap(FingerprintConfig(key_by="got"))}
    cov = np.eye(2) * 4e-4
    for i, (g, r) in enumerate(zip(lead_got, lead_ref)):
        thesis.add_sample(i * 0.08, g, r)
        for m in maps.values():
            m.add_sample(i * 0.08, g, r, cov)
    patched = {name: np.array([m.patch(g, cov, p)[:2] for g, p in zip(client_got, prior)])
               for name, m in maps.items()}
    patched["thesis"] = np.array([thesis.patch(g) for g in client_got])
    for name, p in patched.items():
        e = np.linalg.norm(p - client, axis=1)
        out[f"{name}_reduction_zone"] = float(1 - e[zone].mean() / raw[zone].mean())
        out[f"{name}_reduction_route"] = float(1 - e.mean() / raw.mean())
    out["thesis_hole_fraction"] = float(np.mean([thesis.correction(*g) is None for g in client_got]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--broker", choices=("mosquitto", "embedded"), default="mosquitto")
    ap.add_argument("--rounds", type=int, default=50, help="tile updates to time")
    args = ap.parse_args()
    if args.broker == "mosquitto" and shutil.which("mosquitto") is None and not Path("/usr/sbin/mosquitto").exists():
        ap.error("mosquitto is not installed (apt-get install mosquitto); or use --broker embedded")
    results = {**bench_lookup(filled_map()), **bench_latency(args.broker, args.rounds), **bench_accuracy()}
    for k, v in results.items():
        print(f"{k:32s} {v:.4g}" if isinstance(v, float) else f"{k:32s} {v}")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
