"""The driver against the simulator's emulated RPLidar A1 (sim/lidar_device.py) over a pseudo-terminal, then SLAM."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from assistloc_host.lidar.driver import RPLidarA1
from assistloc_host.sim.lidar_device import LidarPort, PtyEndpoint, RPLidarA1Device
from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import MAZE_CSV, World
from assistloc_host.slam.localizer import Localizer
from assistloc_host.slam.mapper import Slam

POSE = (0.3, 0.4, 0.5)


@pytest.fixture
def device():
    world = World.from_csv(MAZE_CSV)
    model = RPLidarA1Model(world, np.random.default_rng(3))
    still = lambda t: (np.full_like(t, POSE[0]), np.full_like(t, POSE[1]), np.full_like(t, POSE[2]))  # noqa: E731
    port = LidarPort(RPLidarA1Device(model, still, spin_up=0.1), PtyEndpoint())
    t0 = time.monotonic()
    stop = threading.Event()

    def pump() -> None:  # the device runs on the wall clock
        while not stop.is_set():
            port.run_until(time.monotonic() - t0)
            time.sleep(0.001)

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    yield world, port
    stop.set()
    th.join(2)
    port.close()


def check_against_world(world: World, revs, complete: bool) -> None:
    for r in revs:
        assert len(r.ranges) <= 370
        if complete:
            assert len(r.ranges) >= 300
        ok = r.ranges > 0
        truth = world.raycast(POSE[0], POSE[1], POSE[2] + r.angles[ok], 12.0)
        err = np.abs(r.ranges[ok] - truth)
        assert np.median(err) < 0.02 and np.mean(err < 0.1) > 0.97  # noise, and the odd beam at an edge
        assert np.all(np.diff(r.times) >= 0)
        # About 5.5 Hz (0.18 s), stamped on arrival: a reader that stalls at the start of a revolution then gets
        # its first bytes late and in a burst (0.1497 s seen under load), and one that stalls within it stretches
        # it (0.321 s seen with the suite on both cores). Half a revolution (0.09 s) still fails here; two merged
        # ones fail the point count above (at most 370).
        assert 0.11 < r.end_time - r.start_time < 0.5


@pytest.mark.parametrize("express", [False, True])
def test_driver_reads_emulated_device(device, express: bool) -> None:
    world, port = device
    with RPLidarA1(port.path) as lidar:
        info = lidar.get_info()
        assert info.model == 0x18 and info.firmware == (1, 29)
        assert lidar.ensure_healthy().status == 0
        lidar.start_motor()
        lidar.start_scan(express=express)
        revs = lidar.revolutions(3, timeout=5.0)
        assert len(revs) == 3
        # The pty drops what the driver does not read in time (a UART overruns too): on a loaded machine that
        # costs points and resynchronisation, never wrong ranges.
        complete = port.endpoint.dropped == 0
        check_against_world(world, revs, complete)
        if complete:
            assert lidar.counters["bad_bytes"] == 0


def test_slam_and_localizer_on_driver_revolutions(device) -> None:
    world, port = device
    with RPLidarA1(port.path) as lidar:
        lidar.start_scan()
        revs = lidar.revolutions(4, timeout=5.0)
    slam = Slam()
    for r in revs:
        res = slam.process(r.end_time, r, np.array(POSE))
    assert np.hypot(res.pose[0] - POSE[0], res.pose[1] - POSE[1]) < 0.02
    loc = Localizer(slam.grid, np.array(POSE) + np.array([0.2, -0.2, 0.1]))
    for r in revs:
        res = loc.process(r.end_time, r, np.array(POSE))
    assert np.hypot(res.pose[0] - POSE[0], res.pose[1] - POSE[1]) < 0.03
