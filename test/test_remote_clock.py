"""``eha_control.core.remote_clock``: another host's clock from its stamps and our receipts."""

from __future__ import annotations

import random

import pytest

from eha_control.core.remote_clock import RemoteClock

MS = 1_000_000


@pytest.mark.parametrize('offset_ns', [0, 500 * MS, -500 * MS, 3_600_000 * MS])
def test_the_offset_is_the_least_delayed_message(offset_ns):
    """Whatever the two clocks say, ``now`` is the remote time less the smallest latency."""
    rng = random.Random(1)
    c = RemoteClock()
    for i in range(200):
        sent = 10_000 * MS + i * 20 * MS  # local monotonic time of sending
        latency = int(rng.uniform(0.2, 3.0) * MS)
        c.observe(sent + offset_ns, sent + latency)
    err = c.now(50_000 * MS) - (50_000 * MS + offset_ns)
    assert -0.5 * MS < err <= -0.2 * MS + 20_000  # (the drift allowance of one period)


def test_it_follows_a_remote_clock_that_runs_slow_or_fast():
    """50 ppm either way (unsynchronised crystals) over 100 s: within a fraction of a sample."""
    for ppm in (-50.0, 50.0):
        c = RemoteClock(drift_ppm=200.0)
        for i in range(5000):  # 50 Hz for 100 s
            sent = i * 20 * MS
            remote = 7 * MS + int(sent * (1.0 + ppm * 1e-6))
            c.observe(remote, sent + 300_000)
        t = 100_000 * MS
        err = c.now(t) - (7 * MS + int(t * (1.0 + ppm * 1e-6)))
        assert abs(err) < 0.4 * MS, (ppm, err)


def test_a_stamp_no_drift_explains_is_refused():
    c = RemoteClock()
    assert c.observe(1_000 * MS, 10 * MS)
    assert not c.observe(5_000 * MS, 20 * MS)  # 4 s ahead of the estimate: another plant
    assert c.refused == 1 and c.now(30 * MS) == 1_020 * MS
    assert c.observe(900 * MS, 40 * MS)  # a late message is taken (and changes nothing)
    assert abs(c.now(40 * MS) - (1_030 * MS - 6000)) <= 1  # (aged by 200 ppm of 30 ms)
    with pytest.raises(RuntimeError):
        RemoteClock().now(0)
    with pytest.raises(ValueError):
        RemoteClock(drift_ppm=-1.0)
