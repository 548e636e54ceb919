"""--long: minutes at the full telemetry rate while commanding, with zero corrupt frames either way."""

from __future__ import annotations

from hil_tests.robot import named

ODOM_HZ = 100.0


def test_full_rate_soak_without_crc_errors(robot, long_seconds):
    link = robot.link
    rejected_before = dict(link.stats.rejected)
    lost_before, gaps_before = link.stats.seq_lost, link.stats.disconnects
    msgs = robot.record(long_seconds, lambda: robot.wheels(2.0, -2.0))
    status = named(msgs, "STATUS")
    odom = named(msgs, "ODOM")
    assert link.stats.rejected == rejected_before, f"host rejected frames: {link.stats.rejected}"
    assert link.stats.seq_lost == lost_before, f"{link.stats.seq_lost - lost_before} frames lost"
    assert link.stats.disconnects == gaps_before
    assert status[-1]["rx_bad"] == status[0]["rx_bad"], "the board rejected frames from the host"
    assert len(odom) >= 0.95 * ODOM_HZ * long_seconds, f"{len(odom)} ODOM in {long_seconds} s"
