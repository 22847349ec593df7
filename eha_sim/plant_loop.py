"""The plant node's bookkeeping, pure: sample clock, messages of samples, command admission.

``eha_sim.ros.sim_node.PlantNode`` (the sim and every hardware driver) only translates
messages and timers; the decisions are here and unit-tested without ROS:

* the **sample clock**: sample k is stamped ``epoch_ns + k dt``; the run ends after
  ``n_samples`` (0: never);
* **messages of samples**: ``add(reading)`` collects the device's samples and hands back a
  full message (``samples_per_message`` of them, the run's last one possibly fewer) when its
  newest sample is in;
* **command admission**: ``admit(answered_ns, points, rx_ns)`` turns a ``valve_command`` into
  a ``Horizon`` of sample indices, or names why it is refused: off the sample grid, for a
  sample not yet published (``future``), answering a sample more than ``max_age`` samples
  behind the newest published (``stale``: judged by sequence, never by another host's clock),
  or not one current per consecutive sample after the one it answers (``malformed``);
* **one commander at a time**: the plant takes commands from one controller session (the
  command's ``header.frame_id``) at a time.  The first admitted command's session holds the
  plant; a command of any other session is refused (``foreign_session``) until the holder
  has been silent (no command of its session received, admitted or not) for
  ``session_timeout_ns`` on this host's receipt clock; then the next admissible command of
  another session takes over (``session_changes``, ``last_change``).  An empty frame_id is
  one session like any other (the anonymous one: every publisher without a session shares
  it, so the plant cannot tell two of them apart);
* **round trip**: a command's receipt time minus the publication time of the message whose
  newest sample it answers, both on this host's monotonic clock;
* **lockstep**: ``ready(k)``: sample k may be integrated once the command due for it (the one
  answering the newest message e with e + delay <= k) has arrived.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from eha_control.core.histogram import Histogram
from eha_sim.driver import Reading
from eha_sim.horizon import Horizon, due_sample

__all__ = ['PlantLoop', 'PlantTiming', 'RttHistogram']


class RttHistogram(Histogram):
    """Round-trip times in 1 us bins up to 100 ms (plus overflow): O(1) memory, percentiles."""

    __slots__ = ()
    BIN_NS = 1000
    BINS = 100_000

    def __init__(self) -> None:
        super().__init__(self.BIN_NS, self.BINS)


@dataclass(frozen=True)
class PlantTiming:
    """The plant side's loop timing."""

    dt_ns: int  #: sample period [ns]
    batch: int = 1  #: samples per message
    delay: int = 1  #: command deadline [samples]
    n_samples: int = 0  #: samples in the run (0: until shut down)
    max_age: int = 20  #: a command answering a sample this many behind the newest is stale
    #: a session silent this long (receipt clock) loses the plant to the next one [ns]
    session_timeout_ns: int = 10_000_000


class PlantLoop:
    """Sample clock, messages of samples, command admission and the run's statistics."""

    def __init__(self, timing: PlantTiming, epoch_ns: int = 0) -> None:
        self.timing = timing
        self.epoch_ns = epoch_ns
        self.rows: list[Reading] = []  #: the samples of the message being filled
        self.published = -1  #: newest sample published
        self.messages = 0
        self.samples_published = 0
        self.newest_answered = -1  #: newest sample a command admitted answers
        self._pub_ns = array('q', bytes(8 * 4096))  #: publication time by sample % 4096
        self.rtt = RttHistogram()
        self.commands = 0  #: admitted commands
        self.late_commands = 0  #: admitted after the time of their first sample
        self.first_pub_ns: int | None = None
        self._first_k = 0
        self.last_pub_ns: int | None = None
        self.session: str | None = None  #: the controller session holding the plant
        self.session_rx_ns = 0  #: receipt of the holder's newest command (admitted or not)
        self.session_changes = 0  #: sessions that took the plant (the first one counts)
        #: the newest change: (previous session or None, new session, previous one's silence ns)
        self.last_change: tuple[str | None, str, int] | None = None

    # -- the sample clock --------------------------------------------------------------
    def stamp(self, k: int) -> int:
        """The stamp of sample ``k`` [ns]."""
        return self.epoch_ns + k * self.timing.dt_ns

    def last_sample(self) -> int | None:
        """The run's last sample, None for a run without end."""
        n = self.timing.n_samples
        return n - 1 if n else None

    @property
    def done(self) -> bool:
        """Every sample of the run is published."""
        last = self.last_sample()
        return last is not None and self.published >= last

    def due(self, elapsed_ns: int, tolerance_ns: int = 0) -> int:
        """The newest sample whose time has come ``elapsed_ns`` after the epoch (allowing a
        timer that fires ``tolerance_ns`` early), capped at the run's last sample."""
        k = (elapsed_ns + tolerance_ns) // self.timing.dt_ns
        last = self.last_sample()
        return k if last is None else min(k, last)

    def ready(self, k: int) -> bool:
        """Lockstep: the command due for sample ``k`` has arrived (or none is due yet), and
        no sample after the first message before the first command (the handshake: a
        controller still starting would otherwise miss the messages a short deadline lets
        out before it answers)."""
        if self.newest_answered < 0:
            return k < self.timing.batch
        e = due_sample(k, self.timing.delay, self.timing.batch)
        return e < 0 or self.newest_answered >= e

    # -- messages of samples -----------------------------------------------------------
    def add(self, r: Reading) -> list[Reading] | None:
        """Take the device's next sample; a full message's samples once its newest is in."""
        rows = self.rows
        rows.append(r)
        last = self.last_sample()
        if (r.k + 1) % self.timing.batch and r.k != last:
            return None
        self.rows = []
        return rows

    def published_message(self, rows: Sequence[Reading], now_ns: int) -> None:
        """The message holding ``rows`` went out at ``now_ns`` (monotonic)."""
        k = rows[-1].k
        self.published = k
        self._pub_ns[k % 4096] = now_ns
        self.messages += 1
        self.samples_published += len(rows)
        if self.first_pub_ns is None:
            self.first_pub_ns, self._first_k = now_ns, k
        self.last_pub_ns = now_ns

    # -- commands ------------------------------------------------------------------------
    def admit(self, answered_ns: int, points: Sequence[tuple[int, float]], rx_ns: int,
              now_sample_ns: int | None = None, session: str = '') -> Horizon | str:
        """The command as a ``Horizon`` of sample indices, or why it is refused (see the
        module doc).  ``points`` = [(sample stamp_ns, current)]; ``now_sample_ns``, in
        realtime, the time of the newest due sample on the sample clock (a command whose
        first sample is already past it is late, still admitted: its later elements count);
        ``session``: the controller session that sent it (``header.frame_id``)."""
        holder = self.session
        if holder is not None and session != holder:
            if rx_ns - self.session_rx_ns <= self.timing.session_timeout_ns:
                return 'foreign_session'
        elif holder is not None:
            self.session_rx_ns = rx_ns  # the holder is not silent, whatever its command is
        why = self._judge(answered_ns, points)
        if why:
            return why
        if session != holder:  # the first commander, or a take-over from a silent one
            self.last_change = (holder, session, rx_ns - self.session_rx_ns
                                if holder is not None else 0)
            self.session, self.session_rx_ns = session, rx_ns
            self.session_changes += 1
        return self._accept(answered_ns, points, rx_ns, now_sample_ns)

    def _judge(self, answered_ns: int, points: Sequence[tuple[int, float]]) -> str:
        """'' if the command fits the sample grid and the samples published, else why not."""
        dt, epoch = self.timing.dt_ns, self.epoch_ns
        j, rem = divmod(answered_ns - epoch, dt)
        if rem or j < 0:
            return 'off_grid'
        if j > self.published:
            return 'future'
        if j < self.published - self.timing.max_age:
            return 'stale'
        if j <= self.newest_answered:
            return 'duplicate'
        first, rem = divmod(points[0][0] - epoch, dt) if points else (0, 1)
        if rem or first <= j or any(t != epoch + (first + i) * dt
                                    for i, (t, _u) in enumerate(points)):
            return 'malformed'
        return ''

    def _accept(self, answered_ns: int, points: Sequence[tuple[int, float]], rx_ns: int,
                now_sample_ns: int | None) -> Horizon:
        j = (answered_ns - self.epoch_ns) // self.timing.dt_ns
        first = (points[0][0] - self.epoch_ns) // self.timing.dt_ns
        self.newest_answered = j
        self.commands += 1
        if j > self.published - 4096:
            self.rtt.add(rx_ns - self._pub_ns[j % 4096])
        if now_sample_ns is not None and points[0][0] < now_sample_ns:
            self.late_commands += 1
        return Horizon(j, first, tuple(u for _t, u in points), rx_ns)

    def summary(self) -> dict[str, Any]:
        """The run's figures (the summary file, ``/diagnostics``)."""
        wall = ((self.last_pub_ns - self.first_pub_ns) * 1e-9
                if self.first_pub_ns is not None and self.last_pub_ns is not None else 0.0)
        n = self.samples_published
        return {
            'samples_planned': self.timing.n_samples or None,
            'samples_published': n,
            'samples': n,
            'messages': self.messages,
            'last_sample': self.published,
            'samples_per_message': self.timing.batch,
            'wall_s': wall,
            'rate_hz': (self.published - self._first_k) / wall if wall > 0 else None,
            'commands_received': self.commands,
            'late_commands': self.late_commands,
            'rtt_p50_s': self.rtt.percentile(0.50),
            'rtt_p99_s': self.rtt.percentile(0.99),
            'rtt_max_s': self.rtt.max_ns * 1e-9 if self.rtt.n else None,
            'commander_session': self.session,
            'commander_changes': self.session_changes,
            'done': self.done,
        }
