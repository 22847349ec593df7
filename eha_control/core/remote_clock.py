"""Another host's clock seen from this one: its stamps against this host's receipt times.

The plant stamps every sample with its own clock; on a second host that clock may be
milliseconds or seconds away from this one.  A node that must know *which sample is due now*
on the plant's timeline (the reference node: which preview to publish) must not compare the
plant's stamps with its own clock.  ``RemoteClock`` instead learns the offset between the
two from what arrives: every message stamped ``stamp_ns`` (plant clock) and received at
``rx_ns`` (this host's monotonic clock) gives ``stamp_ns - rx_ns = offset - latency``, a
lower bound of the true offset.  The estimate is the largest such bound (the least delayed
message), lowered at ``drift_ppm`` per second between observations so that it follows two
clocks that run at slightly different rates (unsynchronised crystals: tens of ppm) instead
of holding the best bound of the run's start for ever.  ``now(local_ns)`` is then the
plant's time, late by about the smallest one-way latency seen recently (tens to hundreds
of microseconds on a link; well under a sample period).  A message whose bound is more
than ``max_step_ns`` above the estimate (a stamp no drift explains: another plant, a
restarted one) is not taken (``observe`` returns False, ``refused`` counts it).

Pure Python: no ROS.
"""

from __future__ import annotations

__all__ = ['RemoteClock']


class RemoteClock:
    """The offset of a remote clock from this host's monotonic clock (see the module doc)."""

    def __init__(self, drift_ppm: float = 200.0, max_step_ns: int | None = 50_000_000) -> None:
        if not drift_ppm >= 0.0:
            msg = f'RemoteClock needs drift_ppm >= 0, got {drift_ppm!r}'
            raise ValueError(msg)
        self.drift = drift_ppm * 1e-6
        self.offset_ns: int | None = None  #: remote minus local, None before a message
        self._at_ns = 0  #: local time of the estimate
        self.max_step_ns = max_step_ns
        self.observations = 0
        self.refused = 0

    def observe(self, stamp_ns: int, rx_ns: int) -> bool:
        """A message stamped ``stamp_ns`` (remote clock), sent when that time was now,
        received at ``rx_ns`` (local monotonic); False if refused (see the module doc)."""
        bound = stamp_ns - rx_ns
        if self.offset_ns is None:
            self.offset_ns = bound
        else:
            if self.max_step_ns is not None and bound - self.offset_ns > self.max_step_ns:
                self.refused += 1
                return False
            aged = self.offset_ns - int(self.drift * max(0, rx_ns - self._at_ns))
            self.offset_ns = max(bound, aged)
        self._at_ns = rx_ns
        self.observations += 1
        return True

    def now(self, local_ns: int) -> int:
        """The remote clock's time at local monotonic time ``local_ns``."""
        if self.offset_ns is None:
            msg = 'RemoteClock.now before the first observation'
            raise RuntimeError(msg)
        return local_ns + self.offset_ns
