"""Live view figures on the demo run: messages per second a viewer gets, and what `--live` costs the run.

    .venv/bin/python bench/live.py --json OUT [--max-sim-s S]

Runs `assistloc sim --scenario thesis-maze` (the demo) without `--live` and with `--live` and a viewer subscribed
to every channel (the protocol client of tests/foxglove_ws_client.py, in this process), alternating, --repeat
times each. Prints and writes: the fastest wall time of each kind (the command's own "sim X s in Y s wall" line;
the fastest is the least disturbed by other load), its CPU time (the child's rusage; lockstep spins while it waits
for a pty, so CPU follows wall time too), the overheads, the messages published and received, per wall second and
per sim second, and the live server's drop counters. Goal: wall-time overhead <= 10 %.
"""

from __future__ import annotations

import argparse
import asyncio
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import foxglove_ws_client as C  # noqa: E402

ASSISTLOC = str(Path(sys.executable).with_name("assistloc"))
URL = re.compile(r"live: Foxglove can connect to (ws://\S+)")
WALL = re.compile(r"sim ([\d.]+) s in ([\d.]+) s wall")
SUMMARY = re.compile(r"live ws://\S+: (\d+) messages published, (\d+) dropped in the queue, (\d+) viewer outbox "
                     r"overflows, (\d+) errors")


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


async def run(args: list[str], live: bool) -> dict:
    cpu0 = _cpu()
    proc = await asyncio.create_subprocess_exec(ASSISTLOC, "sim", *args, *(["--live", "127.0.0.1:0"] if live else []),
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    session, task = C.Session(), None
    if live:
        while True:
            line = await proc.stderr.readline()
            if not line:
                raise SystemExit("assistloc sim printed no live URL")
            m = URL.search(line.decode())
            if m:
                break
        task = asyncio.create_task(C.watch(m.group(1), session, until_closed_s=7200))
    out, err = await proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"assistloc sim failed:\n{err.decode()[-2000:]}")
    if task is not None:
        await task
    sim_s, wall_s = map(float, WALL.search(out.decode()).groups())
    result = {"sim_s": sim_s, "wall_s": wall_s, "cpu_s": round(_cpu() - cpu0, 2)}
    if live:
        published, dropped, overflows, errors = map(int, SUMMARY.search(out.decode()).groups())
        received = len(session.messages)
        result.update(published=published, received=received, dropped_in_queue=dropped,
                      viewer_overflows=overflows, errors=errors, channels=len(session.channels),
                      bytes_received=sum(len(m.payload) for m in session.messages),
                      messages_per_wall_s=round(received / wall_s, 1), messages_per_sim_s=round(received / sim_s, 1))
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, help="write the figures here")
    p.add_argument("--max-sim-s", type=float, default=900.0, help="cut the demo short (default: the whole demo)")
    p.add_argument("--repeat", type=int, default=1, help="runs of each kind, alternating (default 1)")
    a = p.parse_args()
    out_dir = Path(tempfile.mkdtemp(prefix="assistloc-bench-live-"))
    args = ["--scenario", "thesis-maze", "--quiet", "--max-sim-s", str(a.max_sim_s), "--out", str(out_dir)]
    t0 = time.monotonic()
    plains, lives = [], []
    for _ in range(max(1, a.repeat)):
        plains.append(asyncio.run(run(args, live=False)))
        lives.append(asyncio.run(run(args, live=True)))
    plain, live = min(plains, key=lambda r: r["wall_s"]), min(lives, key=lambda r: r["wall_s"])
    figures = {
        "scenario": "thesis-maze", "plain": plain, "live": live,
        "wall_overhead": round(live["wall_s"] / plain["wall_s"] - 1.0, 3),
        "cpu_overhead": round(live["cpu_s"] / plain["cpu_s"] - 1.0, 3),
        "goal_overhead": 0.10, "bench_wall_s": round(time.monotonic() - t0, 1), "repeat": max(1, a.repeat),
        "all_wall_s": {"plain": [r["wall_s"] for r in plains], "live": [r["wall_s"] for r in lives]},
        "note": "wall times on a machine shared with other jobs; the CPU figure is the steadier one",
    }
    print(f"wall times without / with --live: {figures['all_wall_s']['plain']} / {figures['all_wall_s']['live']}")
    print(f"demo without --live: sim {plain['sim_s']:.0f} s in {plain['wall_s']:.1f} s wall, {plain['cpu_s']:.1f} s CPU")
    print(f"demo with --live and a viewer: {live['wall_s']:.1f} s wall, {live['cpu_s']:.1f} s CPU "
          f"(the command's; the viewer runs in this process)")
    print(f"overhead: wall {100 * figures['wall_overhead']:+.1f} %, CPU {100 * figures['cpu_overhead']:+.1f} % "
          f"(goal <= 10 %)")
    print(f"viewer: {live['received']} of {live['published']} messages on {live['channels']} channels, "
          f"{live['messages_per_wall_s']:.0f}/s wall, {live['messages_per_sim_s']:.0f}/s sim, "
          f"{live['bytes_received'] / 1e6:.1f} MB; dropped in the queue {live['dropped_in_queue']}, "
          f"viewer overflows {live['viewer_overflows']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        write_json(a.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
