"""The device side of commands as horizons (``eha_sim.horizon``): which current each sample
gets, counted by source, and the watchdog's trip and latch."""

from __future__ import annotations

import pytest

from eha_sim.horizon import (BUFFERED, FRESH, IDLE, SAFE, UNCOVERED, HorizonBuffer,
                             due_sample)

MS = 1_000_000


@pytest.mark.parametrize(('delay', 'batch', 'want'), [
    (1, 1, {0: -1, 1: 0, 2: 1, 10: 9}),
    (4, 5, {0: -1, 7: -1, 8: 4, 12: 4, 13: 9, 17: 9, 18: 14}),
    (2, 3, {0: -1, 3: -1, 4: 2, 6: 2, 7: 5}),
])
def test_due_sample_is_the_newest_message_end_e_with_e_plus_delay_at_most_k(delay, batch, want):
    for k, e in want.items():
        assert due_sample(k, delay, batch) == e
        if e >= 0:
            assert (e + 1) % batch == 0 and e + delay <= k < e + batch + delay


def test_fresh_then_buffered_then_uncovered_and_latched():
    """M = 5, d = 4, H = 12; a horizon covers 10 ms after its receipt on the device clock."""
    dev = HorizonBuffer(delay=4, batch=5, timeout_ns=10 * MS)
    assert dev.current_for(0, 0) == (0.0, IDLE)
    # the command answering message 0..4 arrives at 6 ms, covers samples 8..19
    dev.receive(4, 8, [0.1 + 0.01 * i for i in range(12)], 6 * MS)
    # 7 comes before that first horizon's first sample: no command was meant for it
    assert dev.current_for(7, 7 * MS) == (0.0, IDLE) and dev.trips == 0
    assert dev.current_for(8, 8 * MS) == (pytest.approx(0.1), FRESH)
    # 17 ms: the only horizon is 11 ms old (> 10 ms): uncovered, the watchdog trips
    assert dev.current_for(17, 17 * MS) == (0.0, UNCOVERED)
    assert dev.trips == 1 and dev.tripped
    # commands answering samples before the trip (9, 14), taken after it, cannot clear it
    dev.receive(9, 13, [0.2] * 12, 18 * MS)
    assert dev.current_for(18, 18 * MS) == (0.0, UNCOVERED)
    dev.receive(14, 18, [0.3] * 12, 19 * MS)
    assert dev.stale_after_trip == 2
    # one answering sample 19 >= the trip's 17 clears it from its first sample (23) on;
    # before that only the older ones cover 22, and they cannot
    dev.receive(19, 23, [0.4 + 0.01 * i for i in range(12)], 20 * MS)
    assert dev.current_for(22, 22 * MS) == (0.0, UNCOVERED) and dev.tripped
    assert dev.current_for(23, 23 * MS) == (pytest.approx(0.4), FRESH)
    assert not dev.tripped and dev.trips == 1
    # the answer to message 20..24 is lost: 28 is covered by the one answering 19, buffered
    assert dev.current_for(28, 28 * MS) == (pytest.approx(0.45), BUFFERED)
    assert dev.counts == [2, 1, 3, 2, 0]


def test_samples_due_before_the_first_command_arrived_are_idle():
    """The watchdog starts with the first command: the samples whose time came before it
    arrived are idle (no command was ever received), even when the plant judges them later
    (a message of samples taken at once), not uncovered, and nothing trips."""
    dev = HorizonBuffer(delay=4, batch=5, timeout_ns=10 * MS)
    # the first answer (to message 0..4, covering 8..23) arrives late, at 11.5 ms
    dev.receive(4, 8, [0.1] * 16, 11_500_000)
    # the plant judges 8..11 at their own times, before that receipt: idle
    assert [dev.current_for(k, k * MS) for k in range(8, 12)] == [(0.0, IDLE)] * 4
    assert dev.trips == 0 and not dev.tripped
    # from 12 on (after the receipt) the horizon applies
    assert dev.current_for(12, 12 * MS) == (pytest.approx(0.1), FRESH)
    # once armed, a sample no horizon covers in time trips as always
    assert dev.current_for(24, 24 * MS) == (0.0, UNCOVERED) and dev.trips == 1


def test_a_horizon_counts_only_from_its_receipt_on():
    """The device judges each sample at its own time: a command that arrived after a
    sample's time does not apply to it, even when the host asks later (a stalled host)."""
    dev = HorizonBuffer(delay=1, batch=1, timeout_ns=10 * MS)
    dev.receive(0, 1, [0.1, 0.1, 0.1], 0)
    dev.receive(1, 2, [0.2, 0.2, 0.2], 5 * MS)  # arrived at 5 ms
    assert dev.current_for(2, 2 * MS) == (pytest.approx(0.1), BUFFERED)
    assert dev.current_for(3, 5 * MS) == (pytest.approx(0.2), BUFFERED)
    assert dev.current_for(3, None) == (pytest.approx(0.2), BUFFERED)  # lockstep: all arrived


def test_old_and_duplicate_commands_are_ignored_and_safe_state():
    dev = HorizonBuffer(delay=1, batch=1, keep=2)
    assert dev.receive(5, 6, [0.1], 0)
    assert not dev.receive(5, 6, [0.9], 0) and not dev.receive(3, 4, [0.9], 0)
    assert dev.current_for(6) == (pytest.approx(0.1), FRESH)
    dev.disable()
    assert dev.current_for(7) == (0.0, SAFE) and not dev.receive(9, 10, [0.2], 0)
    dev.enable()
    assert dev.receive(9, 10, [0.2], 0) and dev.current_for(10) == (pytest.approx(0.2), FRESH)
    with pytest.raises(ValueError, match='batch >= 1'):
        HorizonBuffer(delay=1, batch=0)


@pytest.mark.parametrize('delay,batch', [(4, 1), (10, 1), (7, 2), (4, 5), (0, 1)])
def test_every_sample_is_fresh_when_each_message_is_answered_on_time(delay, batch):
    """The horizons of the messages after the one due for a sample do not reach back to it:
    the buffer must hold those and the due one (with batch 1 and delay 4, a buffer of four
    horizons held none that covered the sample: every sample went uncovered)."""
    buf = HorizonBuffer(delay, batch)
    n, horizon = 200, max(batch, 3) + batch
    counted = []
    for k in range(n):
        if (k + 1) % batch == 0:
            assert buf.receive(k, k + delay, [float(k + delay + i) for i in range(horizon)], 0)
        u, source = buf.current_for(k)
        if k >= delay + batch - 1:  # from the first sample a command can be due for
            assert (u, source) == (float(k), FRESH), (k, u, source)
            counted.append(k)
    assert len(counted) == n - delay - batch + 1 and buf.trips <= 1
