"""Coverage-guided fuzzing of the parsers that take bytes from outside (atheris, libFuzzer's engine).

    python bench/fuzz.py --seconds 600 --strict --json bench/out/fuzz.json   # every target, 10 min each
    python bench/fuzz.py --seconds 30 --targets frame,lidar

Each target runs in its own process for --seconds. A failure is what the issue calls a defect: an exception that
is not the parser's own error type, a hang (libFuzzer -timeout), or a value the parser accepts that it must not
(a non-finite number in a CARMEN record or in the VDA 5050 state after an order). Failures are counted and the
fuzzer carries on (they do not stop the run); the first few are kept as hex with their message.
Without atheris installed (`pip install atheris`: Linux x86-64 and macOS wheels) it falls back to
hypothesis-generated random inputs, without coverage guidance, and says so in the JSON ("engine").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "protocol")]

TARGETS = ("frame", "got", "lidar", "carmen", "pgm", "vda5050")
KEEP = 5  # failing inputs kept per target


class Failure(Exception):
    """The oracle's verdict: the parser did something a correct one would not."""


def _finite(values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def load_targets():
    """name -> function(bytes) raising Failure (or an unexpected exception) on a defect."""
    import numpy as np

    from assistloc_host.emulator.loader import FirmwareModules
    from assistloc_host.fleet.vda5050 import Vda5050Agent, Vda5050Schemas
    from assistloc_host.lidar.protocol import ProtocolParser
    from assistloc_host.link.codec import StreamDecoder
    from assistloc_host.maps.map_server import MapFormatError, parse_pgm
    from assistloc_host.slam.carmen import CarmenFormatError, CarmenScan, parse_line

    micropython = types.ModuleType("micropython")
    micropython.const = lambda v: v
    got = FirmwareModules({"micropython": micropython}).load("got_receiver")
    sys.modules["got_receiver_for_fuzz"] = got   # exec'd by the loader, not imported: instrumented by hand

    def frame(data: bytes) -> None:
        dec = StreamDecoder()
        for m in dec.feed(data[: len(data) // 2]) + dec.feed(data[len(data) // 2:]):
            if not isinstance(m.fields, dict):
                raise Failure("decoded message without fields")

    def got_frames(data: bytes) -> None:
        parser = got.GotParser(lambda: None)
        parser.feed(data)
        parser.feed(data, len(data) // 2)
        if parser.count > got.MAX_BEACONS:
            raise Failure(f"{parser.count} beacons in one frame")

    def lidar(data: bytes) -> None:
        if not data:
            return
        p = ProtocolParser()
        p.expect((None, 0x81, 0x82, 0x04, 0x06, data[0])[data[0] % 6])
        for i in range(1, len(data), 7):
            for item in p.feed(data[i:i + 7]):
                if hasattr(item, "angle_deg") and not 0.0 <= item.angle_deg < 360.0:
                    raise Failure(f"node angle {item.angle_deg}")

    def carmen(data: bytes) -> None:
        for lineno, line in enumerate(data.decode("latin-1").splitlines(), 1):
            try:
                rec = parse_line(line, lineno)
            except CarmenFormatError:
                continue
            if rec is None:
                continue
            values = [rec.t, *np.ravel(rec.pose)] if not isinstance(rec, CarmenScan) else [
                rec.t, *np.ravel(rec.odom_pose), *np.ravel(rec.laser_pose), *np.ravel(rec.ranges)]
            if not _finite(values):
                raise Failure(f"line {lineno}: non-finite value accepted")

    def pgm(data: bytes) -> None:
        try:
            pixels, maxval = parse_pgm(data)
        except MapFormatError:
            return
        if pixels.size and (pixels.min() < 0 or pixels.max() > maxval):
            raise Failure("pixel outside 0..maxval accepted")

    schemas = Vda5050Schemas()
    header = b'{"headerId":1,"timestamp":"2026-01-01T00:00:00.000Z","version":"2.0.0","manufacturer":"acme",' \
             b'"serialNumber":"r1",'

    def vda5050(data: bytes) -> None:
        agent = Vda5050Agent("acme", "r1", "maze", schemas)
        topic = agent.subscriptions[data[0] % 2] if data else agent.subscriptions[0]
        payload = header + data[1:] if data and data[0] & 2 else data[1:]
        agent.receive(topic, payload, 0.0)
        json.dumps(agent.state_body(), allow_nan=False)   # ValueError here: NaN carried into the state

    return {"frame": frame, "got": got_frames, "lidar": lidar, "carmen": carmen, "pgm": pgm, "vda5050": vda5050}


def seeds(name: str) -> list[bytes]:
    """Valid inputs the fuzzer starts from (built by our own encoders where there is one)."""
    if name == "frame":
        from assistloc_host.link.codec import encode

        return [encode("PING", 1, token=7) + encode("SET_PARAM", 2, param=1, value=120)]
    if name == "got":
        from assistloc_host.sim.got import encode_distances

        return [encode_distances(0x123456, 3, 10, [(40, 42929, 12000), (41, 42930, 9000)])]
    if name == "lidar":
        from assistloc_host.lidar.protocol import encode_node

        return [b"\x01\xa5\x5a\x05\x00\x00\x40\x81" + b"".join(encode_node(i == 0, 40, i * 9.0, 800.0)
                                                           for i in range(12))]
    return SEEDS[name]


SEEDS = {
    "carmen": [b"ODOM 1.0 2.0 0.5 0.1 0.0 0.0 12.5 host 12.5\n"
               b"FLASER 5 1.0 2.0 1.5 3.0 4.0 0.0 0.0 0.0 0.0 0.0 0.0 20.0 host 20.1\n"],
    "pgm": [b"P5\n2 2\n255\n\x00\x10\x20\xff", b"P2\n2 1\n255\n3 4\n"],
    "vda5050": [b'\x02"headerId":1}',
                b'\x00{"timestamp":"2026-01-01T00:00:00.000Z","version":"2.0.0","manufacturer":"acme",'
                b'"serialNumber":"r1","headerId":2,"orderId":"o1","orderUpdateId":0,"edges":[],"nodes":[{"nodeId":'
                b'"n1","sequenceId":0,"released":true,"actions":[],"nodePosition":{"x":2.0,"y":1.0,"mapId":"maze"}}]}'],
}
# libFuzzer dictionary entries: the tokens a text format's defects hide behind.
TOKENS = {"carmen": ["nan", "inf", "-inf", "1e308", "1e400", "ODOM", "FLASER", "ROBOTLASER1", "1e7"],
          "vda5050": ["NaN", "Infinity", "-Infinity", "1e400", "[[[[[[[[", "{\"a\":{\"a\":", "\"nodePosition\"",
                      "\"theta\":", "\"allowedDeviationXY\":"],
          "pgm": ["P5", "P2", "65535", "255", "#"]}


class Tally:
    """Executions and failures of one worker, written to a JSON file every second (libFuzzer may end the
    process without running Python's exit handlers)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.executions = 0
        self.failures = 0
        self.kinds: dict[str, int] = {}
        self.examples: list[dict] = []
        self._last = 0.0

    def record(self, data: bytes, exc: BaseException) -> None:
        self.failures += 1
        # One kind per oracle verdict or exception type: line numbers and values vary from input to input.
        kind = f"{type(exc).__name__}: {re.sub(r'[0-9]+', 'N', ' '.join(str(exc).split()))[:80]}" \
            if isinstance(exc, Failure) else type(exc).__name__
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if len(self.examples) < KEEP:
            self.examples.append({"input_hex": data[:200].hex(), "error": f"{type(exc).__name__}: {exc}"[:300]})
        self.flush(force=True)   # failures are rare: none is lost when libFuzzer ends the process

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last >= 1.0:
            self._last = now
            tmp = self.out.with_suffix(".tmp")
            tmp.write_text(json.dumps({"executions": self.executions, "failures": self.failures,
                                       "kinds": self.kinds, "examples": self.examples}))
            os.replace(tmp, self.out)


def worker(name: str, seconds: float, out: Path, engine: str) -> None:
    if engine == "atheris":
        import atheris

        # Coverage for our code only: instrumenting every loaded function (numpy, jsonschema) takes minutes.
        with atheris.instrument_imports(include=["assistloc_host", "assistloc_protocol"]):
            targets = load_targets()
        got = sys.modules.get("got_receiver_for_fuzz")
        if got is not None:
            for f in (got.GotParser.feed, got.GotParser._frame):
                atheris.instrument_func(f)
    else:
        targets = load_targets()
    fn = targets[name]
    tally = Tally(out)
    sys.setrecursionlimit(3000)

    def one(data: bytes) -> None:
        tally.executions += 1
        try:
            fn(data)
        except Exception as exc:   # every exception reaching here is a defect the oracle counts
            tally.record(data, exc)
        tally.flush()

    if engine == "atheris":
        corpus = Path(tempfile.mkdtemp(prefix=f"fuzz-{name}-"))
        for i, seed in enumerate(seeds(name)):
            (corpus / f"seed{i}").write_bytes(seed)
        options = [f"-max_total_time={int(seconds)}", "-timeout=10", "-rss_limit_mb=2048", "-max_len=4096",
                   "-print_final_stats=1"]
        if name in TOKENS:
            words = corpus.parent / f"{corpus.name}.dict"
            words.write_text("".join(f"{json.dumps(t)}\n" for t in TOKENS[name]))
            options.append(f"-dict={words}")
        atheris.Setup([sys.argv[0], *options, str(corpus)], one)
        try:
            atheris.Fuzz()
        finally:
            tally.flush(force=True)
        return
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    deadline = time.monotonic() + seconds
    starts = st.sampled_from(seeds(name))
    data = st.one_of(st.binary(max_size=4096),
                     st.tuples(starts, st.binary(max_size=64), st.integers(0, 4096)).map(
                         lambda t: t[0][:t[2]] + t[1] + t[0][t[2]:]))

    @settings(max_examples=10**9, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(data)
    def run(d: bytes) -> None:
        if time.monotonic() > deadline:
            raise TimeoutError
        one(d)

    try:
        run()
    except TimeoutError:
        pass
    tally.flush(force=True)


def engine_available() -> str:
    import importlib.util

    if importlib.util.find_spec("atheris") is not None:
        return "atheris"
    return "hypothesis-random (atheris not installed: no coverage guidance)"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="time per target (default 20; the issue's bar: 600)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when any target had a failure")
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated subset of {','.join(TARGETS)}")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "out" / "fuzz.json", metavar="PATH")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--engine", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.seconds, args.out, args.engine)
        return 0
    names = [t for t in args.targets.split(",") if t]
    unknown = sorted(set(names) - set(TARGETS))
    if unknown or not args.seconds > 0:
        ap.error(f"unknown targets {unknown}" if unknown else "--seconds must be > 0")
    engine = engine_available()
    kind = "atheris" if engine == "atheris" else "hypothesis"
    results = {}
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "tally.json"
            t0 = time.monotonic()
            proc = subprocess.run([sys.executable, __file__, "--worker", name, "--seconds", str(args.seconds),
                                   "--out", str(out), "--engine", kind], capture_output=True, text=True,
                                  timeout=args.seconds * 3 + 120)
            wall = time.monotonic() - t0
            tally = json.loads(out.read_text()) if out.exists() else {"executions": 0, "failures": 0, "kinds": {},
                                                                      "examples": []}
        stats = {}
        for ln in proc.stderr.splitlines():
            if ln.startswith("stat::"):
                key, _, value = ln[len("stat::"):].partition(":")
                stats[key.strip()] = value.strip()
        if "number_of_executed_units" in stats:   # libFuzzer's own count includes the last second
            tally["executions"] = max(tally["executions"], int(stats["number_of_executed_units"]))
        if proc.returncode != 0:   # libFuzzer stopped the worker: a hang (-timeout), out of memory, or a crash
            reason = next((ln for ln in proc.stderr.splitlines() if "ERROR: libFuzzer" in ln or "==ERROR" in ln),
                          proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "no output")
            tally["failures"] += 1
            tally["kinds"][f"worker exit {proc.returncode}: {reason[:100]}"] = 1
        results[name] = {"executions": tally["executions"], "failures": tally["failures"],
                         "execs_per_s": round(tally["executions"] / wall, 1), "seconds": round(wall, 1),
                         "kinds": tally["kinds"], "examples": tally["examples"]}
        print(f"{name:8} {tally['executions']:>10} executions {tally['failures']:>8} failures "
              f"({results[name]['execs_per_s']:.0f}/s over {wall:.0f} s)"
              + (f"  {dict(list(tally['kinds'].items())[:3])}" if tally["failures"] else ""), flush=True)
    report = {"engine": engine, "seconds_per_target": args.seconds, "python": platform.python_version(),
              "machine": platform.machine(), "note": "wall time on a shared machine (other jobs running)",
              "targets": results}
    write_json(args.json, report)
    print(f"wrote {args.json}")
    failed = [name for name, r in results.items() if r["failures"]]
    if failed:
        print(f"FAILURES in {', '.join(failed)} (examples in {args.json})")
    return 1 if failed and args.strict else 0


if __name__ == "__main__":
    sys.exit(main())
