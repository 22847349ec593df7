"""Test helper process: this machine's own 1 kHz timing, measured beside a realtime run.

    python test/grid_probe.py --duration 3.0 [--rate 1000] [--wait-file F]

Sleeps to a ``--rate`` grid for ``--duration`` seconds, as the plant node's tick does, and
counts the periods it came a whole period late for (a *missed* period, the plant node's
``missed_samples``), and its worst lateness.  No rclpy and no work per period: what it
misses is what the machine does to any process at that moment (VM stalls, a CPU cgroup's
quota, other people's work), not the cost of the loop.  Started in the same process tree
as the nodes of a test, it is in the same CPU cgroup (``robot-class``) as they are.

With ``--wait-file F`` it starts once F exists (the test touches it when the loop runs).
Prints one JSON line ``{"periods": n, "missed": m, "missed_fraction": m / n,
"max_late_s": ..., "late_periods": ...}`` and exits 0; SIGINT/SIGTERM end it early (it
still prints).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time


def measure(duration_s: float, rate_hz: float = 1000.0,
            stop: list[int] | None = None, work_s: float = 0.0) -> dict[str, float | int]:
    """Sleep to the grid for ``duration_s``, then spin ``work_s`` each period (the work of a
    tick); the missed periods and the worst lateness."""
    stop = stop if stop is not None else []
    work_ns = int(work_s * 1e9)
    dt = int(round(1e9 / rate_hz))
    t0 = time.monotonic_ns()
    n_total = int(round(duration_s * rate_hz))
    k = 0
    missed = 0
    late_periods = 0  # periods whose tick came more than half a period late
    max_late = 0
    while k < n_total and not stop:
        due = t0 + (k + 1) * dt
        now = time.monotonic_ns()
        if now < due:
            time.sleep((due - now) / 1e9)
            now = time.monotonic_ns()
        late = now - due
        max_late = max(max_late, late)
        if late > dt // 2:
            late_periods += 1
        if work_ns:
            end = time.monotonic_ns() + work_ns
            while time.monotonic_ns() < end:
                pass
        skip = max(0, late) // dt  # whole periods behind: those ticks never happened
        missed += skip
        k += 1 + skip
    periods = max(1, k)
    return {'periods': periods, 'missed': missed, 'missed_fraction': missed / periods,
            'late_periods': late_periods, 'max_late_s': max_late * 1e-9}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--duration', type=float, default=3.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--work-us', type=float, default=0.0, help='CPU spun per period [us]')
    ap.add_argument('--wait-file', default='')
    ap.add_argument('--wait-timeout', type=float, default=120.0)
    args = ap.parse_args(argv)
    stop: list[int] = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.append(signum))
    if args.wait_file:
        end = time.monotonic() + args.wait_timeout
        while not stop and not os.path.exists(args.wait_file) and time.monotonic() < end:
            time.sleep(0.01)
    out = measure(args.duration, args.rate, stop, args.work_us * 1e-6)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
