"""What each agent core costs on a Raspberry Pi 4: CPU seconds per sim second in the thesis experiment.

    PYTHONPATH=host:protocol .venv/bin/python bench/agent_cpu.py --json OUT [--max-sim-s S]

The lockstep thesis-maze experiment runs as `assistloc sim` runs it; every call into a robot's agent core
(RobotAgent.on_message, on_scan, control) is timed with time.thread_time, the CPU time of this thread alone, so
the simulator, the emulated boards (firmware, physics, sensor models), the MQTT threads and the other robots are
not counted. A robot is timed while it works: from its agent's start (the lead at once, a client once the map is
shared) to the end of its route. `with_io` adds what the agent's I/O shell does on the robot too: decoding the
board link (Link.poll) and the lidar stream (RPLidarA1.poll), framing commands (Link.send). The estimates the
experiment records for its report (RobotAgent.record) are listed under by_call but counted in neither.
`by_variant` splits the core by estimator: the agent runs every variant the report compares (the client three
fusion EKFs and two range filters, the lead SLAM and four EKFs), a deployed robot one of them; `shared` is what
no variant owns (decoding, odometry, multilateration, fingerprint patching, navigation).
`pi4_core_fraction_drive_only` is what a deployed robot (`estimators = "drive"` in its agent file) runs: the
shared part plus its drive set's own variants, taken from the same run's split.

pi4_core_fraction = cpu_per_sim_s x PI4_FACTOR, the share of one Pi 4 core the agent needs. PI4_FACTOR = 3.5: a
Pi 4's Cortex-A72 core at 1.5 GHz runs single-threaded CPython about 3-4 x slower than one core of this machine
(an AMD EPYC server core; pyperformance-style results for the Pi 4 against x86 server cores fall in that range),
and 3.5 is the middle of it. Goal (issue 16): lead <= 0.25, client <= 0.05 of a Pi 4 core.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

ROOT = Path(__file__).resolve().parent.parent
for sub in ("host", "protocol"):
    sys.path.insert(0, str(ROOT / sub))

from assistloc_host.agent.estimators import role_variants  # noqa: E402
from assistloc_host.experiment.lockstep import LockstepExperiment, RobotRun  # noqa: E402
from assistloc_host.fingerprint.map import FingerprintConfig  # noqa: E402
from assistloc_host.sim.scenario import load_scenario  # noqa: E402

PI4_FACTOR = 3.5
GOAL = {"lead": 0.25, "client": 0.05}
CORE_CALLS = ("on_message", "on_scan", "control")
BOOKKEEPING_CALLS = ("record",)
RANGE_CALLS = ("start", "odometry", "heading", "range")  # a range estimator's inputs


class CallTimer:
    """Thread CPU time of the calls of one robot, summed per call name while the robot works."""

    def __init__(self, run: RobotRun, clock) -> None:
        self.run = run
        self.clock = clock  # sim time
        self.ns: dict[str, int] = defaultdict(int)
        self.calls: dict[str, int] = defaultdict(int)
        self.t_active: float | None = None
        self._bank = None
        self._slam_timed = False

    def _wrap_variants(self) -> None:
        """Time each estimator of the agent's bank (made again when the agent sets its start pose) and SLAM."""
        agent = self.run.agent
        if agent.bank is self._bank:
            return
        self._bank = agent.bank
        for v, f in agent.bank.filters.items():
            self.wrap(f, "process", f"variant.{v}")
        for v, est in agent.bank.ranging.items():
            for name in RANGE_CALLS:
                self.wrap(est, name, f"variant.{v}")
        if agent.slam is not None and not self._slam_timed:
            self._slam_timed = True
            self.wrap(agent.slam, "process", "variant.slam_matcher")

    def wrap(self, obj: object, name: str, key: str) -> None:
        inner = getattr(obj, name)

        def timed(*args, **kwargs):
            if not self.run.active or self.run.t_end is not None:
                return inner(*args, **kwargs)
            if self.t_active is None:
                self.t_active = self.clock()
            if not key.startswith("variant."):
                self._wrap_variants()
            t0 = time.thread_time_ns()
            try:
                return inner(*args, **kwargs)
            finally:
                self.ns[key] += time.thread_time_ns() - t0
                self.calls[key] += 1

        setattr(obj, name, timed)  # an instance attribute: the experiment looks the method up on the object

    def figures(self) -> dict | None:
        """None for a robot whose agent never started (the run stopped before the map was shared)."""
        run = self.run
        if self.t_active is None:
            return None
        sim_s = (run.t_end if run.t_end is not None else self.clock()) - self.t_active
        core = sum(self.ns[k] for k in CORE_CALLS) * 1e-9
        io = sum(v for k, v in self.ns.items() if k.startswith("io.")) * 1e-9
        per = core / sim_s if sim_s > 0 else float("nan")
        per_io = (core + io) / sim_s if sim_s > 0 else float("nan")
        return {"role": run.cfg.role, "sim_s": round(sim_s, 2), "cpu_s": round(core, 3),
                "cpu_per_sim_s": round(per, 4), "pi4_core_fraction": round(per * PI4_FACTOR, 4),
                "with_io": {"cpu_s": round(core + io, 3), "cpu_per_sim_s": round(per_io, 4),
                            "pi4_core_fraction": round(per_io * PI4_FACTOR, 4)},
                "by_call": {k: {"calls": self.calls[k], "cpu_s": round(v * 1e-9, 3)}
                            for k, v in sorted(self.ns.items()) if not k.startswith("variant.")},
                "by_variant": self._variants(core, sim_s)}

    def _variants(self, core: float, sim_s: float) -> dict:
        """CPU per sim second and Pi 4 share of each estimator alone, and of what they share."""
        out = {k[len("variant."):]: v * 1e-9 for k, v in self.ns.items() if k.startswith("variant.")}
        out["shared"] = core - sum(out.values())
        return {k: {"cpu_s": round(v, 3), "pi4_core_fraction": round(v / sim_s * PI4_FACTOR, 4)}
                for k, v in sorted(out.items())}


def measure(seed: int | None, max_sim_s: float) -> dict:
    scenario = load_scenario("thesis-maze")
    with LockstepExperiment(scenario, seed=seed, max_sim_s=max_sim_s) as exp:
        timers = {}
        for rid, run in exp.runs.items():
            timer = CallTimer(run, lambda: exp.sim.t)
            for name in CORE_CALLS + BOOKKEEPING_CALLS:
                timer.wrap(run.agent, name, name)
            timer.wrap(run.link, "poll", "io.link_poll")
            timer.wrap(run.link, "send", "io.link_send")
            if run.lidar is not None:
                timer.wrap(run.lidar, "poll", "io.lidar_poll")
            timers[rid] = timer
        wall0, cpu0 = time.monotonic(), time.process_time()
        result = exp.run()
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
        robots = {rid: t.figures() for rid, t in timers.items()}
    roles = {}
    for role, goal in GOAL.items():
        mine = [r for r in robots.values() if r is not None and r["role"] == role]
        if mine:
            worst = max(r["pi4_core_fraction"] for r in mine)
            roles[role] = {"pi4_core_fraction": worst, "goal": goal, "meets_goal": worst <= goal,
                           "cpu_per_sim_s": max(r["cpu_per_sim_s"] for r in mine),
                           "pi4_core_fraction_with_io": max(r["with_io"]["pi4_core_fraction"] for r in mine)}
    for r in robots.values():
        if r is not None:
            # A deployed robot (`estimators = "drive"`) runs only its drive set: what no variant owns plus those.
            own = role_variants(r["role"], "drive", FingerprintConfig().reference)
            share = sum(v["pi4_core_fraction"] for k, v in r["by_variant"].items()
                        if k == "shared" or k in own or (k == "slam_matcher" and "slam" in own))
            r["pi4_core_fraction_drive_only"] = round(share, 4)
    for role, fig in roles.items():
        fig["pi4_core_fraction_drive_only"] = max(r["pi4_core_fraction_drive_only"] for r in robots.values()
                                                  if r is not None and r["role"] == role)
        fig["meets_goal_drive_only"] = fig["pi4_core_fraction_drive_only"] <= fig["goal"]
    return {"scenario": scenario.name, "seed": seed if seed is not None else scenario.run.seed,
            "sim_s": round(result.sim_s, 2), "notes": result.notes, "pi4_factor": PI4_FACTOR, **roles,
            "robots": robots, "whole_run": {"wall_s": round(wall, 1), "process_cpu_s": round(cpu, 1)},
            "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    ap.add_argument("--max-sim-s", type=float, default=900.0, help="stop the experiment after this much sim time")
    args = ap.parse_args(argv)
    out = measure(args.seed, args.max_sim_s)
    print(json.dumps(out, indent=2))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
