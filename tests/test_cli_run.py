"""The robot-running verbs end to end: `assistloc sim` on a short scenario and `assistloc agent` against an
emulated board, through the command line's own `main` (options, files written, exit status)."""

from __future__ import annotations

import json
import logging
import threading

import pytest

from assistloc_host.cli import main
from fleet_fixtures import free_port


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """The verbs configure the root logger (logging.basicConfig) as a program would; not for the next test."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_sim_runs_a_short_scenario_and_writes_its_report_maps_and_ground_truth(tmp_path, capsys):
    report = tmp_path / "report.json"
    out = tmp_path / "work"
    code = main(["sim", "--scenario", "empty", "--max-sim-s", "3", "--quiet", "--out", str(out),
                 "--report", str(report)])
    assert code == 0
    text = capsys.readouterr().out
    assert "lead    GoT raw" in text and "sim 3.0 s in" in text
    figures = json.loads(report.read_text())
    assert figures, "an empty report"
    assert (out / "map-lead.yaml").is_file() and (out / "map-lead.pgm").is_file()  # the lead's SLAM map
    assert any((out / "ground_truth").iterdir())


def test_sim_refuses_a_bad_option_before_running(capsys):
    assert main(["sim", "--scenario", "empty", "--realtime", "-1", "--quiet"]) == 2
    assert "--realtime SPEED must be > 0" in capsys.readouterr().err


@pytest.mark.emulator
@pytest.mark.broker
def test_agent_runs_a_robot_from_its_files_against_the_emulated_board(tmp_path, capsys):
    from assistloc_host.commands._robot import emulated_robot
    from assistloc_host.emulator.board import EmulatedBoard
    from assistloc_host.emulator.realtime import run_realtime
    from assistloc_host.experiment.recording import control_topic, device_topic
    from assistloc_host.record import iter_messages
    from assistloc_host.robot import load_robot

    robot_file = tmp_path / "client.toml"
    robot_file.write_text("[board]\nprofile = \"pico\"\n[wheels]\nradius = 0.04\nbase = 0.25\n")
    robot = load_robot(robot_file)
    model = emulated_robot(robot)  # the emulated robot has the file's wheels, as the real one would
    agent_file = tmp_path / "agent.toml"
    record = tmp_path / "run.mcap"
    beacons = ", ".join(f"{{ id = {i}, x = {x}, y = {y}, z = {z} }}" for i, x, y, z in model.beacons)
    agent_file.write_text(f'robot_id = "c1"\nrole = "client"\nrobot = "client.toml"\nrecord = "{record}"\n'
                          f'fingerprint_db = "{tmp_path / "fp.sqlite"}"\n'
                          f'beacons = [{beacons}]\n[broker]\nurl = "embedded://127.0.0.1:{free_port()}"\n')
    with EmulatedBoard(model, robot.board_overrides()) as board:
        stop = threading.Event()
        runner = threading.Thread(target=run_realtime, args=(board, stop.is_set), daemon=True)
        runner.start()
        spun = []
        watcher = threading.Thread(target=lambda: [spun.append(abs(model.omega[1])) or stop.wait(0.05)
                                                   for _ in range(40)], daemon=True)
        watcher.start()
        try:
            # The board named on the command line, not in the file.
            code = main(["agent", "--config", str(agent_file), "--port", board.device_path, "--duration", "2.5"])
        finally:
            watcher.join()
            stop.set()
            runner.join()
    assert code == 0, capsys.readouterr().err
    assert max(spun) > 1.0  # the start-up magnetometer calibration spun the wheels
    topics = {m.topic for m in iter_messages(record)}
    assert {device_topic("c1"), control_topic("c1")} <= topics  # it read the board and commanded its wheels


def test_agent_on_port_emulator_runs_its_own_emulated_board_with_the_robot_files_wheels(tmp_path, capsys):
    from assistloc_host.emulator.robot_model import SimpleRobot
    from assistloc_host.experiment.recording import device_topic
    from assistloc_host.record import iter_messages

    (tmp_path / "client.toml").write_text("[board]\nprofile = \"pico\"\n[wheels]\nradius = 0.04\nbase = 0.25\n")
    record = tmp_path / "run.mcap"
    beacons = ", ".join(f"{{ id = {i}, x = {x}, y = {y}, z = {z} }}" for i, x, y, z in SimpleRobot().beacons)
    agent_file = tmp_path / "agent.toml"
    agent_file.write_text(f'robot_id = "c1"\nrole = "client"\nrobot = "client.toml"\nrecord = "{record}"\n'
                          f'fingerprint_db = "{tmp_path / "fp.sqlite"}"\n'
                          f'beacons = [{beacons}]\n[broker]\nurl = "embedded://127.0.0.1:{free_port()}"\n')
    assert main(["agent", "--config", str(agent_file), "--port", "emulator", "--duration", "2.0"]) == 0, \
        capsys.readouterr().err
    frames = [m for m in iter_messages(record) if m.topic == device_topic("c1")]
    assert len(frames) > 20  # it talked to a board that no one else started


def test_agent_refuses_a_robot_file_with_a_bad_key(tmp_path, capsys):
    (tmp_path / "r.toml").write_text("[wheels]\nradius = 0\n")
    agent = tmp_path / "a.toml"
    agent.write_text('robot_id = "c1"\nrole = "client"\nrobot = "r.toml"\n'
                     'beacons = [{ id = 1, x = 0.0, y = 0.0, z = 3.0 }]\n')
    assert main(["agent", "--config", str(agent)]) == 2
    err = capsys.readouterr().err
    assert "robot:" in err and "r.toml: [wheels]: radius must be > 0" in err


@pytest.mark.parametrize("given, used", [(None, "1"), ("2", "2")])
def test_the_command_loads_blas_with_one_thread_unless_told(given, used):
    """Before a verb imports numpy, main() asks for one BLAS thread; a user's OPENBLAS_NUM_THREADS stays."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    probe = ("import os, sys\nfrom assistloc_host.cli import main\nassert 'numpy' not in sys.modules\n"
             "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\nprint(os.environ['OPENBLAS_NUM_THREADS'])")
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == used
