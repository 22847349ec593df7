"""The device side of commands as horizons: which current each sample gets, and the watchdog.

Packetized predictive control (Quevedo & Nesic, IEEE TAC 2011): every command carries the
currents for the next samples (a *horizon*), predicted by the controller.  The device keeps
the newest horizons it received and applies, at sample k, the element for k of the newest one
that covers k.  A late or lost command then costs a prediction one message older, not a held
or zeroed current.

``HorizonBuffer.current_for(k, t_ns)`` decides sample k at its own sample time ``t_ns`` (a
device's clock: the buffer never looks at when the host process got round to asking):

* a horizon *covers* k if it holds an element for k, arrived at or before ``t_ns`` and not more
  than ``timeout_ns`` before it (its receipt time, on the device's clock);
* the sample is **fresh** if the newest covering horizon answers the message due for k (the
  newest one whose last sample e has e + delay <= k), **buffered** if it is an older one;
* **uncovered** if none covers k: the watchdog trips and latches 0 A until a horizon that
  answers a sample at or after the trip covers a sample (a command sent before the trip, taken
  from a queue after it, proves nothing about the controller now);
* **idle** before the first horizon ever arrived, and for the samples before that horizon's
  first one (0 A, the watchdog not yet armed: no command was ever meant for them);
* **safe** while the device is disabled (``disable()``: the plant's e-stop or a driver
  fault; 0 A, every horizon held dropped, until ``enable()``).

The sim (``eha_sim.driver.SimDriver``), the UDP device emulator and any device firmware run this
one logic; the plant node only forwards the horizons.  Pure Python: no ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ['BUFFERED', 'FRESH', 'IDLE', 'SAFE', 'SOURCES', 'UNCOVERED', 'Horizon',
           'HorizonBuffer', 'due_sample']

FRESH, BUFFERED, UNCOVERED, IDLE, SAFE = 0, 1, 2, 3, 4
#: source code -> name, as ``applied_current`` and the summaries give them (the contract's
#: ``SOURCE_CODES``)
SOURCES = ('fresh', 'buffered', 'uncovered', 'idle', 'safe')


def due_sample(k: int, delay: int, batch: int) -> int:
    """The newest sample e that ends a message (e = j batch + batch - 1) with e + delay <= k;
    -1 if none: the command answering e is the one due for sample k."""
    j = (k - delay + 1) // batch - 1
    return j * batch + batch - 1 if j >= 0 else -1


@dataclass(frozen=True)
class Horizon:
    """One command: the currents for samples ``first`` .. ``first + len(currents) - 1``."""

    answered: int  #: the newest sample of the message it answers
    first: int  #: the sample its first current is for
    currents: tuple[Any, ...]
    rx_ns: int  #: receipt time on the device's clock

    @property
    def end(self) -> int:
        """One past the last sample it covers."""
        return self.first + len(self.currents)


class HorizonBuffer:
    """The newest ``keep`` horizons and the watchdog latch (see the module doc).

    ``keep`` defaults to ``delay // batch + 4``: the horizons answering the messages after the
    one due for a sample (``delay // batch`` of them, which do not reach back to it yet), the
    due one and three older ones to ride through lost or late commands."""

    def __init__(self, delay: int, batch: int, timeout_ns: int | None = None,
                 keep: int | None = None, zero: Any = 0.0, uncovered: Any = None) -> None:
        if keep is None and delay >= 0 and batch >= 1:
            keep = delay // batch + 4
        if delay < 0 or batch < 1 or keep is None or keep < 1:
            msg = f'HorizonBuffer needs delay >= 0, batch >= 1, keep >= 1; got {delay}, {batch}, {keep}'
            raise ValueError(msg)
        self.delay, self.batch, self.timeout_ns, self.keep = delay, batch, timeout_ns, keep
        self.zero = zero  #: the current while idle or safe
        self.uncovered = zero if uncovered is None else uncovered  #: the watchdog's current
        self.held: list[Horizon] = []  #: newest last
        self.disabled = False
        self.armed = False  #: a horizon has arrived
        self.arm_sample = 0  #: the first sample of the first horizon: the watchdog's start
        self.arm_rx_ns = 0  #: its receipt: a sample due before it is idle (no command yet)
        self.tripped = False
        self.trip_sample: int | None = None  #: the sample the watchdog tripped at
        self.trips = 0
        self.counts = [0, 0, 0, 0, 0]  #: samples by source (FRESH ... SAFE)
        self.stale_after_trip = 0  #: horizons answering a sample before the trip, taken after

    def receive(self, answered: int, first: int, currents: Sequence[Any], rx_ns: int) -> bool:
        """Take a horizon; False (and ignored) if it is not newer than the newest held."""
        held = self.held
        if self.disabled or (held and answered <= held[-1].answered):
            return False
        if self.tripped and self.trip_sample is not None and answered < self.trip_sample:
            self.stale_after_trip += 1
        held.append(Horizon(answered, first, tuple(currents), rx_ns))
        if len(held) > self.keep:
            del held[0]
        if not self.armed:
            self.armed, self.arm_sample, self.arm_rx_ns = True, first, rx_ns
        return True

    def disable(self) -> None:
        """The safe state: 0 A from now on, the horizons held dropped, until ``enable``."""
        self.disabled = True
        self.held.clear()

    def enable(self) -> None:
        """Leave the safe state: the next horizon that arrives is applied."""
        self.disabled = False

    def newest(self) -> Horizon | None:
        """The newest horizon held."""
        return self.held[-1] if self.held else None

    def current_for(self, k: int, t_ns: int | None = None) -> tuple[Any, int]:
        """(current, source) for sample ``k`` at its sample time ``t_ns`` (None: every held
        horizon has arrived, as in lockstep and offline).  Counts the source."""
        if self.disabled:
            self.counts[SAFE] += 1
            return self.zero, SAFE
        if not self.armed or k < self.arm_sample or (t_ns is not None
                                                     and t_ns < self.arm_rx_ns):
            self.counts[IDLE] += 1
            return self.zero, IDLE
        timeout = self.timeout_ns
        floor = self.trip_sample if self.tripped else None
        for h in reversed(self.held):
            if not h.first <= k < h.end:
                continue
            if t_ns is not None and (h.rx_ns > t_ns or (
                    timeout is not None and t_ns - h.rx_ns > timeout)):
                continue
            if floor is not None and h.answered < floor:
                break  # sent before the trip: cannot clear it
            self.tripped = False
            source = FRESH if h.answered == due_sample(k, self.delay, self.batch) else BUFFERED
            self.counts[source] += 1
            return h.currents[k - h.first], source
        if not self.tripped:
            self.tripped = True
            self.trip_sample = k
            self.trips += 1
        self.counts[UNCOVERED] += 1
        return self.uncovered, UNCOVERED

    def summary(self) -> dict[str, int]:
        """Samples by source, watchdog trips, stale horizons after a trip."""
        out = {f'samples_{name}': n for name, n in zip(SOURCES, self.counts)}
        out.update(watchdog_trips=self.trips, stale_after_trip=self.stale_after_trip)
        return out
