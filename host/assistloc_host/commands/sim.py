"""`assistloc sim`: the lead + client experiment in the simulator, with the thesis-style table."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from assistloc_host.commands._live import add_live_arguments, open_live

HELP = "run the lead + client experiment in a simulated scenario and print the thesis-style accuracy table"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="thesis-maze", help="built-in name (thesis-maze, aau-lab, warehouse-long, empty) or TOML file")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's random seed")
    p.add_argument("--report", metavar="OUT.json", help="write the figures as JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--out", metavar="DIR", help="working folder (fingerprint databases, ground truth)")
    p.add_argument("--record", metavar="FILE.mcap", help="record every agent input and estimate (see assistloc replay)")
    p.add_argument("--max-sim-s", type=float, default=None,
                   help="stop after this much sim time (default: the scenario's run.duration or 900 s, the larger)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_live_arguments(p)
    p.add_argument("--realtime", type=float, nargs="?", const=1.0, default=None, metavar="SPEED",
                   help="hold the run to the wall clock (times SPEED, default 1), e.g. to watch it --live")


def run(args: argparse.Namespace) -> int:
    from assistloc_host.experiment.lockstep import LockstepExperiment
    from assistloc_host.report.experiment_report import (interference_zone_mask, report_dict, robot_metrics,
                                                         table_text, write_report, zone_error)
    from assistloc_host.sim.scenario import ScenarioError, load_scenario

    from assistloc_host.errors import UserInputError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.max_sim_s is not None and not args.max_sim_s > 0:
        raise UserInputError(f"--max-sim-s must be > 0, got {args.max_sim_s}")
    try:
        scenario = load_scenario(args.scenario)
    except (ScenarioError, FileNotFoundError) as e:
        print(f"assistloc sim: {e}", file=sys.stderr)
        return 2
    say = None if args.quiet else (lambda text: print(f"\r{text:<78}", file=sys.stderr))

    def tick(t: float) -> None:
        print(f"\rsim t = {t:6.1f} s", end="", file=sys.stderr, flush=True)

    from assistloc_host.experiment.sinks import FanOut, RealtimePacer

    if args.realtime is not None and not args.realtime > 0:
        raise UserInputError(f"--realtime SPEED must be > 0, got {args.realtime}")
    live = open_live(args, scenario=scenario)
    if live is not None:
        say = live.also_log(say, "assistloc.sim")
    recorder = None
    if args.record:
        from assistloc_host.experiment.recording import ExperimentRecorder

        # The scenario as typed (name or file), so that replay can load it again.
        recorder = ExperimentRecorder(args.record, args.scenario, args.seed)
    max_sim_s = args.max_sim_s if args.max_sim_s is not None else max(900.0, scenario.run.duration)
    with LockstepExperiment(scenario, args.out, seed=args.seed, max_sim_s=max_sim_s, progress=say,
                            recorder=FanOut.of(recorder, live and live.sink)) as exp:
        if live is not None:
            live.watch(exp.sim, lambda: exp.sim.t)
        if args.realtime is not None:
            exp.sim.add_consumer(RealtimePacer(args.realtime))
        cpu0 = time.process_time()
        try:
            result = exp.run(None if args.quiet else tick)
        finally:
            if recorder is not None:
                recorder.close()
        cpu_s = time.process_time() - cpu0  # every thread's: the live server's publisher and the SDK's included
        if not args.quiet:
            print(file=sys.stderr)
        exp.sim.write_ground_truth(exp.out_dir / "ground_truth")
        _write_maps(exp)
        metrics = robot_metrics(result)
        print(table_text(result, metrics))
        zone = zone_error(result, interference_zone_mask(scenario))
        if "zone_fixes" in zone:  # a run cut short before the client drove has no figures
            print("\nclient GoT mean error (m)      whole route   interference zone")
            for key, label in (("got_raw", "raw"), ("got_patched", "patched, ours"),
                               ("got_thesis_patched", "patched, thesis weighting")):
                if f"{key}_mean_err" in zone:
                    print(f"  {label:28} {zone[f'{key}_mean_err']:11.3f} {zone[f'{key}_zone_mean_err']:13.3f}")
            print(f"  ({zone['zone_fixes']} fixes in the zone; the thesis map left "
                  f"{100 * zone.get('thesis_holes', 0):.0f} % of the client's fixes in holes)")
        print(f"\nsim {result.sim_s:.1f} s in {result.wall_s:.1f} s wall, {cpu_s:.1f} s CPU "
              f"({result.sim_s / result.wall_s:.1f}x real time)")
        for note in result.notes:
            print(f"note: {note}")
        if args.report:
            write_report(args.report, report_dict(result, metrics, {"client_got_error": zone}))
        if args.plots:
            from assistloc_host.report.plots import write_plots

            for path in write_plots(result, scenario.world, args.plots):
                print(f"wrote {path}")
        if live is not None:
            live.finish()
            print(live.close())
    return 0


def _write_maps(exp) -> None:
    """Each SLAM map as map_server files in the working folder (map-{robot}.yaml and .pgm)."""
    from assistloc_host.slam.map_io import save_map

    for rid, run in exp.runs.items():
        if run.agent.slam is not None:
            save_map(run.agent.slam.grid, exp.out_dir / f"map-{rid}.yaml")
