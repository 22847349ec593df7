"""The recorder's running account of the samples it keeps: counts, gaps, lag (pure).

``eha_control.ros.recorder_node`` hands every message of a series topic (``SERIES_TOPICS``:
``trajectory_msgs/JointTrajectory``, one point per sample) to ``SampleLedger.add`` with the
message's header stamp and point count (``eha_msgs_py.cdr.trajectory_span``) and its receive
time.  A reliable reader gets each writer's messages in order, so per topic the ledger only
keeps the next stamp it expects:

* a message at that stamp: ``n`` new samples;
* a message after it: the samples in between are **missing** (a gap; they will not come
  later: a reliable reader delivers in order, and a sample its writer no longer holds is
  reported lost, never late);
* a message before it: its samples up to the expected stamp are **duplicates** (the sim's
  lockstep start-up handshake re-publishes its first message; a second writer on the topic
  would also land here).

Missing samples before a topic's first message cannot be told from a late start: the report
(``eha_control.bag.run_data``) counts those against the plant's published count.

**Lag** (realtime only: stamps on the recorder's clock) is the receive time minus the stamp of
the message's newest sample, ``stamp + (n - 1) dt``: how far the bag is behind the plant.  It
goes into a histogram of ``LAG_BIN_NS`` bins (percentiles at any time, O(1) memory for runs of
any length).  Stamps below ``SIM_TIME_MAX_NS`` are simulated time (lockstep): no lag.
"""

from __future__ import annotations

from typing import Any

from eha_control.core.histogram import Histogram

__all__ = ['LAG_BIN_NS', 'LagHistogram', 'SIM_TIME_MAX_NS', 'SampleLedger', 'TopicLedger']

#: stamps below ~11.6 days since the epoch are simulated time (lockstep starts at 0)
SIM_TIME_MAX_NS = 10**15
LAG_BIN_NS = 100_000  #: lag histogram bin [ns] (0.1 ms)
_LAG_BINS = 100_000  #: bins up to 10 s; later lags go to an overflow bin (the maximum is kept)


class LagHistogram(Histogram):
    """Lags [ns] in ``LAG_BIN_NS`` bins up to 10 s (plus overflow): count, percentiles, max."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__(LAG_BIN_NS, _LAG_BINS)

    def summary(self) -> dict[str, Any] | None:
        if not self.n:
            return None
        return {'p50': self.percentile(0.5), 'p99': self.percentile(0.99),
                'max': self.max_ns * 1e-9, 'n': self.n}


class TopicLedger:
    """One series topic's account (see the module doc)."""

    __slots__ = ('messages', 'samples', 'duplicates', 'missing', 'gaps', 'lost_messages',
                 'first_ns', 'next_ns', 'largest_gap', 'last_lag_ns')

    def __init__(self) -> None:
        self.messages = 0
        self.samples = 0  #: distinct samples kept
        self.duplicates = 0  #: samples received again
        self.missing = 0  #: samples of the gaps between messages
        self.gaps = 0  #: gaps (holes in the stamp sequence)
        self.largest_gap = 0  #: samples of the largest gap
        self.lost_messages = 0  #: messages DDS reported lost to this reader (message_lost)
        self.first_ns: int | None = None
        self.next_ns: int | None = None  #: the stamp the next message should have
        self.last_lag_ns: int | None = None

    def summary(self) -> dict[str, Any]:
        return {'messages': self.messages, 'samples': self.samples,
                'duplicates': self.duplicates, 'missing_in_gaps': self.missing,
                'gaps': self.gaps, 'largest_gap_samples': self.largest_gap,
                'lost_messages_dds': self.lost_messages, 'first_stamp_ns': self.first_ns,
                'next_stamp_ns': self.next_ns}


class SampleLedger:
    """Every series topic's ``TopicLedger`` and the recorder's lag, at sample period ``dt_ns``."""

    def __init__(self, dt_ns: int) -> None:
        if dt_ns <= 0:
            msg = f'SampleLedger: the sample period must be > 0 ns, got {dt_ns}'
            raise ValueError(msg)
        self.dt_ns = dt_ns
        self.topics: dict[str, TopicLedger] = {}
        self.lag = LagHistogram()

    def topic(self, name: str) -> TopicLedger:
        led = self.topics.get(name)
        if led is None:
            led = self.topics[name] = TopicLedger()
        return led

    def add(self, led: TopicLedger, stamp_ns: int, n: int, rx_ns: int) -> int:
        """One message of ``n`` samples from ``stamp_ns`` on, received at ``rx_ns``; returns
        the samples missing right before it (0 without a gap)."""
        dt = self.dt_ns
        led.messages += 1
        end = stamp_ns + n * dt
        nxt = led.next_ns
        gap = 0
        if nxt is None:
            led.first_ns = stamp_ns
            led.samples += n
            led.next_ns = end
        elif stamp_ns >= nxt:
            gap = (stamp_ns - nxt) // dt
            if gap:
                led.missing += gap
                led.gaps += 1
                led.largest_gap = max(led.largest_gap, gap)
            led.samples += n
            led.next_ns = end
        else:
            old = min(n, (nxt - stamp_ns + dt - 1) // dt)
            led.duplicates += old
            if end > nxt:
                led.samples += n - old
                led.next_ns = end
        if stamp_ns >= SIM_TIME_MAX_NS:
            lag = rx_ns - (end - dt)
            led.last_lag_ns = lag
            self.lag.add(lag)
        return gap

    def lost(self, led: TopicLedger, count: int) -> None:
        """DDS reported ``count`` more messages of this topic lost to the reader."""
        led.lost_messages += count

    def complete(self, expect: int) -> bool:
        """Every topic seen holds at least ``expect`` distinct samples."""
        return all(t.samples >= expect for t in self.topics.values())

    def missing_by_topic(self) -> dict[str, int]:
        return {k: t.missing for k, t in sorted(self.topics.items())}

    def lost_by_topic(self) -> dict[str, int]:
        return {k: t.lost_messages for k, t in sorted(self.topics.items())}

    def summary(self) -> dict[str, Any]:
        """The account as JSON-able values (the bag's ``eha.recorder_summary``)."""
        return {'sample_period_ns': self.dt_ns,
                'topics': {k: t.summary() for k, t in sorted(self.topics.items())},
                'missing_by_topic': self.missing_by_topic(),
                'lost_messages_by_topic': self.lost_by_topic(),
                'lag_s': self.lag.summary()}
