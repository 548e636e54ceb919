"""Device clock: tick unwrapping and the least-squares offset/drift fit against known truth."""

import random

import pytest

from assistloc_host.link.device_clock import DeviceClock, TickUnwrapper


def test_unwrap_is_monotonic_across_many_wraps():
    u = TickUnwrapper(16)
    true = 60_000
    out = []
    rng = random.Random(1)
    for _ in range(5000):
        true += rng.randrange(0, 30_000)  # steps under half a period
        out.append(u.unwrap(true % 65536))
    assert out[-1] - out[0] == true - (60_000 + (out[0] - 60_000))
    assert all(b >= a for a, b in zip(out, out[1:]))
    assert out[-1] > 50 * 65536


def test_unwrap_tolerates_a_small_step_back_over_the_wrap():
    u = TickUnwrapper(30)
    top = (1 << 30) - 10
    assert u.unwrap(top) == top
    assert u.unwrap(5) == (1 << 30) + 5
    assert u.unwrap(top - 3) == top - 3  # stamped just before the wrap, arriving after it


def test_bad_tick_bits_named():
    with pytest.raises(ValueError, match="tick_bits"):
        TickUnwrapper(0)


def test_fit_recovers_offset_and_drift_from_noisy_probes():
    rng = random.Random(7)
    offset, drift = 400.25, 80e-6  # host = offset + (1 + drift) * device; device ~600 s, no wrap
    clock = DeviceClock(tick_bits=32, window=64)
    for k in range(64):
        host_at_device = 1000.0 + 0.5 * k
        device_s = (host_at_device - offset) / (1 + drift)
        up, down = 0.002 + rng.uniform(0, 2e-4), 0.002 + rng.uniform(0, 2e-4)
        t_us = int(round(device_s * 1e6)) % (1 << 32)
        clock.add_probe(host_at_device - up, host_at_device + down, clock.device_seconds(t_us))
    assert clock.drift == pytest.approx(drift, abs=5e-6)
    assert clock.to_host(device_s) == pytest.approx(offset + (1 + drift) * device_s, abs=2e-4)
    assert 0 < clock.residual_us < 200


def test_a_queued_reply_is_left_out_of_the_fit():
    clock = DeviceClock()
    for k in range(10):
        clock.add_probe(10.0 + k - 0.001, 10.0 + k + 0.001, float(k))
    clock.add_probe(20.0 - 0.001, 20.0 + 0.5, 10.0)  # answered half a second late
    assert clock.to_host(5.0) == pytest.approx(15.0, abs=1e-6)
    assert clock.residual_us < 1


def test_reset_starts_a_new_epoch_without_a_fit():
    clock = DeviceClock()
    clock.add_probe(1.0, 1.002, 0.5)
    assert clock.synced
    clock.reset(24)
    assert not clock.synced and clock.to_host(1.0) is None
    assert clock.tick_bits == 24 and clock.epoch == 1
