"""Counts of durations in fixed bins: O(1) memory, and percentiles cheap enough to take from a
1 kHz loop's own thread (the plant node's RTT, the recorder's lag, once a second each)."""

from __future__ import annotations

from array import array

__all__ = ['Histogram']


class Histogram:
    """Durations [ns] in ``bins`` bins of ``bin_ns`` (plus one overflow bin, where only the
    maximum is known).  A percentile walks coarse counts of ``GROUP`` bins each, then the
    bins of one of them: about 1 000 + ``GROUP`` steps, where a cumulative sum over every bin
    took over a millisecond at 100 000 bins."""

    GROUP = 100
    __slots__ = ('bin_ns', 'bins', 'coarse', 'counts', 'max_ns', 'n')

    def __init__(self, bin_ns: int, bins: int) -> None:
        self.bin_ns, self.bins = bin_ns, bins
        self.counts = array('q', bytes(8 * (bins + 1)))
        self.coarse = array('q', bytes(8 * (bins // self.GROUP + 1)))
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        """One duration [ns] (a negative one counts as 0)."""
        i = ns // self.bin_ns if ns > 0 else 0
        if i > self.bins:
            i = self.bins
        self.counts[i] += 1
        self.coarse[i // self.GROUP] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile(self, q: float) -> float | None:
        """The q-quantile [s]: the upper edge of its bin, at most the maximum (the maximum in
        the overflow bin); None without samples."""
        if not self.n:
            return None
        i = self._bin_of_rank(q * self.n)
        if i >= self.bins:
            return self.max_ns * 1e-9
        return min((i + 1) * self.bin_ns, self.max_ns) * 1e-9

    def _bin_of_rank(self, rank: float) -> int:
        """The first bin whose cumulative count reaches ``rank`` (what ``numpy.searchsorted``
        on the cumulative counts gives, side left)."""
        if rank <= 0:
            return 0
        counts, group, total = self.counts, self.GROUP, 0
        for g, c in enumerate(self.coarse):
            if c and total + c >= rank:
                for i in range(g * group, min(len(counts), (g + 1) * group)):
                    total += counts[i]
                    if total >= rank:
                        return i
            total += c
        return len(counts) - 1
