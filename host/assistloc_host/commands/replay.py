"""`assistloc replay FILE`: re-run estimation from a recorded experiment and compare with the recorded estimates."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "re-run estimation offline from a recorded experiment (MCAP) and report how far it is from the recording"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="MCAP recording of `assistloc sim --record FILE`")
    p.add_argument("--json", metavar="OUT", help="write the deviations as JSON")
    p.add_argument("--scenario", help="build the agents from this scenario (name or TOML file) instead of the "
                                      "one named in the recording")
    p.add_argument("--tolerance", type=float, default=None, help="largest client position deviation accepted, "
                                                                 "m (default 0.001)")
    p.add_argument("--allow-config-change", action="store_true",
                   help="replay even if the agent configuration differs from the recorded one")


def run(args: argparse.Namespace) -> int:
    from assistloc_host.experiment.replay import DEFAULT_TOLERANCE, ReplayError, replay
    from assistloc_host.sim.scenario import ScenarioError, load_scenario

    from assistloc_host.errors import UserInputError

    tolerance = DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    if not tolerance >= 0:
        raise UserInputError(f"--tolerance must be >= 0 m, got {tolerance}")
    try:
        scenario = load_scenario(args.scenario) if args.scenario else None
        result = replay(args.file, scenario, check_config=not args.allow_config_change)
    except (ReplayError, ScenarioError, FileNotFoundError) as e:
        print(f"assistloc replay: {e}", file=sys.stderr)
        return 2
    print(table_text(result))
    ok = result.reproduced(tolerance)
    for note in result.notes:
        print(f"note: {note}")
    role = "client" if any(r.role == "client" for r in result.robots.values()) else "lead"
    print(f"\n{role} estimates {'reproduced' if ok else 'NOT reproduced'} within {tolerance * 1000:g} mm "
          f"(worst {result.worst(role) * 1000:.4f} mm)")
    if args.json:
        out = result.to_dict()
        out.update(tolerance=tolerance, reproduced=ok)
        Path(args.json).write_text(json.dumps(out, indent=2, allow_nan=False))
    return 0 if ok else 1


def table_text(result) -> str:
    """One line per robot and estimator variant, then the commands and frames per robot."""
    lines = [f"{result.path}: scenario {result.scenario}, seed {result.seed}, {result.events} events replayed, "
             f"{result.tiles_applied} fingerprint tiles applied",
             f"{'robot':<8}{'role':<8}{'estimator':<18}{'compared':>9}{'max pos mm':>12}{'max yaw mrad':>14}"
             f"{'unmatched':>10}", "-" * 79]
    for rid, r in result.robots.items():
        for variant, d in r.estimates.items():
            lines.append(f"{rid:<8}{r.role:<8}{variant:<18}{d.compared:>9}{d.max_position * 1e3:>12.4f}"
                         f"{d.max_yaw * 1e3:>14.4f}{d.unmatched:>10}")
    lines.append("")
    for rid, r in result.robots.items():
        lines.append(f"{rid}: {r.frames} device frames ({r.frames_dropped} dropped), {r.scans} lidar revolutions, "
                     f"{r.commands} wheel commands (max difference {r.max_command_diff:.2e} rad/s)"
                     + (f", {r.maps} occupancy maps ({r.maps_refused} refused)" if r.maps or r.maps_refused else ""))
    return "\n".join(lines)
