"""Protocol throughput: host (C COBS) and pure-Python codecs, and the wire load of the nominal telemetry mix.

    python bench/protocol.py --json bench/out/protocol.json
"""

from __future__ import annotations

import argparse
import platform
import random
import sys
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "host"), str(ROOT / "protocol")]

from assistloc_host.link import codec  # noqa: E402
from assistloc_host.link.random_messages import load_encoder, random_message, si_fields  # noqa: E402
from assistloc_protocol import schema  # noqa: E402
from assistloc_protocol.frames import FrameDecoder, FrameEncoder  # noqa: E402

# Nominal telemetry mix (Hz). A GoT packet carries one tuple per beacon heard: the lab had 5 beacons.
MIX_HZ = {schema.T_ODOM: 100.0, schema.T_MAG: 75.0, schema.T_GOT: 12.5, schema.T_BATTERY: 1.0, schema.T_STATUS: 1.0}
GOT_BEACONS = 5
UART_BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


def mix_messages(n: int, seed: int = 1):
    """n messages drawn in the proportions of the nominal mix."""
    rng = random.Random(seed)
    types = list(MIX_HZ)
    weights = [MIX_HZ[t] for t in types]
    out = []
    for t in rng.choices(types, weights, k=n):
        m = random_message(rng, t)
        if t == schema.T_GOT:
            beacons = [[rng.randrange(1 << 24), rng.randrange(256), rng.randrange(1 << 16)] for _ in range(GOT_BEACONS)]
            m = m._replace(items=beacons)
        out.append(m)
    return out


def best_rate(fn, n: int, repeats: int) -> float:
    """Items per second of the fastest of several runs (the others were disturbed by the shared machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--frames", type=int, default=50_000, help="frames per host-codec run")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    messages = mix_messages(args.frames)
    fields = [(m.type_id, m.seq, si_fields(m)) for m in messages]
    frames = [codec.encode(t, s, **f) for t, s, f in fields]
    stream = b"".join(frames)
    chunks = [stream[i:i + 4096] for i in range(0, len(stream), 4096)]  # serial-port-sized reads

    def host_encode():
        enc = codec.encode
        for t, s, f in fields:
            enc(t, s, **f)

    def host_decode():
        dec = codec.StreamDecoder()
        for c in chunks:
            dec.feed(c, 0.0)
        assert dec.ok == len(frames), dec.counts

    n_py = max(args.frames // 10, 1)  # the pure codec is about ten times slower
    enc = FrameEncoder()
    loaded = [(m.type_id, m.seq) + load_encoder(enc, m) for m in messages[:n_py]]
    py_stream = stream[:sum(len(f) for f in frames[:n_py])]

    def py_encode():
        e = enc.encode
        for t, s, count, tail in loaded:
            e(t, s, count, tail)

    def py_decode():
        got = [0]

        def on_frame(t, s, v):
            got[0] += 1

        dec = FrameDecoder(on_frame)
        dec.feed(py_stream)
        assert got[0] == n_py

    sizes = {}
    for t in MIX_HZ:
        sample = next(m for m in messages if m.type_id == t)
        sizes[schema.BY_ID[t][1]] = len(codec.encode(t, 0, **si_fields(sample)))
    bytes_per_s = sum(MIX_HZ[t] * sizes[schema.BY_ID[t][1]] for t in MIX_HZ)

    result = {
        "host_decode_fps": round(best_rate(host_decode, len(frames), args.repeats)),
        "host_encode_fps": round(best_rate(host_encode, len(frames), args.repeats)),
        "py_decode_fps": round(best_rate(py_decode, n_py, args.repeats)),
        "py_encode_fps": round(best_rate(py_encode, n_py, args.repeats)),
        "telemetry_bytes_per_s": round(bytes_per_s, 1),
        "uart_115200_fraction": round(bytes_per_s * UART_BITS_PER_BYTE / 115200, 4),
        "frame_bytes": sizes,
        "mix_hz": {schema.BY_ID[t][1]: hz for t, hz in MIX_HZ.items()},
        "got_beacons_per_packet": GOT_BEACONS,
        "python": platform.python_version(),
    }
    for k, v in result.items():
        print(f"{k:24s} {v}")
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
