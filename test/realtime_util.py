"""Baselines for the realtime tests, measured in the same run as what they judge.

A 1 kHz loop on this shared 2-core VM (or under ``../shared/tools/robot-class``) misses
samples because the machine stalls its processes, not only because of the loop's own cost.
A fixed bound ("900-1100 Hz") then fails beside other people's work and passes a loop that
got slower on an idle machine.  Here the machine is measured beside the loop instead:

* ``grid_probe.py`` sleeps to the same 1 kHz grid as the plant node, in a process of its own
  started from the test (so in the same CPU cgroup), while the loop runs, and counts the
  periods it came a whole period late for;
* ``allowed_missed_fraction`` turns that into the fraction of samples the loop may miss;
* ``loop_ns`` is the machine's Python speed (the loop ``robot-class`` times), for the pure
  figures of ``eha bench``.

Calibration (2026-12-17, this VM, load average 2-2.5 from other engineers' work): the default
loop missed 9.1 % of 3000 samples while the probe missed 4.8 %; under robot-class (which
slowed the machine 1.7x then) 19.8 % against 16.2 %.  On a quiet machine the README's bench
round measured 1.4 % missed (68 per 5 s) for the loop.  The loop's ticks carry about 0.3 ms
of work each, so a stall the idle probe survives can still make the loop miss a period: the
loop may miss up to ``FACTOR`` times the probe's fraction plus ``FLOOR``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent

FACTOR = 2.5  #: the loop's missed fraction may be this many times the probe's ...
FLOOR = 0.03  #: ... plus this (the loop's own misses on a quiet machine: 1.4 %)
#: the CPU the loop takes at 1 kHz: its three nodes and ``eha run``'s monitor, about 1.1 cores
#: of this VM (bench 2026-12-13: nodes 0.83, monitor about 0.25; 1.09 measured 2026-12-17) ...
LOOP_CORES = 1.1
#: ... and the idle CPU it needs beside that to be woken on time: on a 2-core VM whose other
#: processes leave less than LOOP_CORES + HEADROOM cores (or under robot-class's quota) the
#: loop's ticks queue behind them.  Measured 2026-12-17 with 0.83 cores taken by others: the
#: probe missed 2.0 % and the loop 12.5 % (rate 875 Hz, 1477 lost commands): a 1 kHz loop of
#: four Python processes cannot keep its deadlines then, and its rate is not judged.
HEADROOM = 0.5
#: the sim keeps the grid: (planned samples - 1) / its wall time, within this of the rate
#: (the last sample is published at its planned time, late by at most one stall: 45 ms of 3 s)
PACING_TOL = 0.015


def free_cores(probe: dict[str, Any]) -> float:
    """The cores other processes (or this cgroup's quota) left the test while the probe ran."""
    return min(probe['cap_cores'], probe['cores'] - probe['others_cores'])


def machine_can_run_the_loop(probe: dict[str, Any], need: float = LOOP_CORES + HEADROOM
                             ) -> tuple[bool, str]:
    """(True, '') when the machine left the test ``need`` cores during the run (default: the
    loop's timing is judged); else (False, why): then a realtime test judges only what does
    not depend on the CPU (the grid, the accounting, a complete run) and warns
    (``RealtimeNotJudged``)."""
    free = free_cores(probe)
    if free >= need:
        return True, ''
    return False, (f'the machine left {free:.2f} cores (quota {probe["cap_cores"]:.2f}, '
                   f'other processes {probe["others_cores"]:.2f} of {probe["cores"]:.0f}); this '
                   f'test needs {need:g}: its timing bounds are not judged in this run')


class RealtimeNotJudged(UserWarning):
    """A realtime bound was not judged: the machine did not leave the loop its CPU."""


def allowed_missed_fraction(probe: dict[str, Any]) -> float:
    """The fraction of its samples a loop may miss beside a probe that missed ``probe``'s."""
    return FACTOR * float(probe['missed_fraction']) + FLOOR


def _busy_ticks() -> tuple[int, int]:
    """(busy, total) clock ticks of all CPUs so far (/proc/stat)."""
    f = [int(v) for v in Path('/proc/stat').read_text().split('\n', 1)[0].split()[1:]]
    idle = f[3] + (f[4] if len(f) > 4 else 0)  # idle + iowait
    return sum(f[:8]) - idle, sum(f[:8])


def _tree_ticks(pid: int) -> int:
    """utime + stime (+ of waited-for children) of ``pid`` and its live descendants."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f'/proc/{p}/stat').read_text().rsplit(')', 1)[1].split()
            total += sum(int(v) for v in fields[11:15])
            for t in Path(f'/proc/{p}/task').iterdir():
                todo += [int(c) for c in (t / 'children').read_text().split()]
        except OSError:
            continue
    return total


def cpu_cap_cores() -> float:
    """The CPU quota of this process's cgroup in cores (cgroup v2 cpu.max or v1
    cfs_quota_us), or the number of CPUs when there is none (``robot-class`` sets one)."""
    ncpu = float(os.cpu_count() or 1)
    for line in Path('/proc/self/cgroup').read_text().splitlines():
        hid, ctrls, path = line.split(':', 2)
        if hid == '0' and ctrls == '':
            f = Path('/sys/fs/cgroup') / path.lstrip('/') / 'cpu.max'
            if f.is_file():
                q, per = f.read_text().split()
                if q != 'max':
                    return min(ncpu, int(q) / int(per))
        elif 'cpu' in ctrls.split(','):
            d = Path('/sys/fs/cgroup/cpu') / path.lstrip('/')
            try:
                q = int((d / 'cpu.cfs_quota_us').read_text())
                per = int((d / 'cpu.cfs_period_us').read_text())
            except (OSError, ValueError):
                continue
            if q > 0:
                return min(ncpu, q / per)
    return ncpu


class CpuWindow:
    """The CPU of the machine between ``__init__`` and ``result()``: all of it, this test's
    process tree's (the loop's processes are its children), the rest (other people's work)
    and this cgroup's quota, in cores."""

    def __init__(self) -> None:
        self.t0, (self.busy0, _) = time.monotonic(), _busy_ticks()
        self.ours0 = _tree_ticks(os.getpid())

    def result(self) -> dict[str, float]:
        t1, (busy1, _) = time.monotonic(), _busy_ticks()
        ours1 = _tree_ticks(os.getpid())
        hz, dt = os.sysconf('SC_CLK_TCK'), max(1e-3, t1 - self.t0)
        busy, ours = (busy1 - self.busy0) / hz / dt, (ours1 - self.ours0) / hz / dt
        return {'cores': float(os.cpu_count() or 1), 'cap_cores': cpu_cap_cores(),
                'busy_cores': busy, 'ours_cores': ours, 'others_cores': max(0.0, busy - ours)}


def start_probe(duration_s: float, rate_hz: float = 1000.0) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(HERE / 'grid_probe.py'), '--duration',
                             str(duration_s), '--rate', str(rate_hz)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def probe_result(p: subprocess.Popen[str], timeout: float = 30.0) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout)
    return dict(json.loads(out.strip().splitlines()[-1]))


def run_with_probe(cmd: list[str], *, env: dict[str, str], cwd: Path, duration_s: float,
                   timeout: float = 120.0) -> tuple[int, str, str, dict[str, Any]]:
    """Run ``eha run ... --json`` and, while its loop runs, the grid probe.

    The probe starts at ``eha run``'s first progress line with t > 0 (within a second of the
    first sample) and runs for the rest of the planned duration (at least 1 s).  Returns
    (exit code, stdout, stderr, the probe's result)."""
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    started = threading.Event()
    t_start = time.monotonic()

    def read_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            err.append(line)
            got = re.search(r't = +([0-9.]+) s', line)
            if got and float(got.group(1)) > 0.0:
                started.set()
        started.set()  # (ended without a loop: let the caller see why)

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    probe = None
    try:
        started.wait(timeout)
        if proc.poll() is None:
            times = re.findall(r't = +([0-9.]+) s', ''.join(err))
            t_loop = float(times[-1]) if times else 0.0
            probe = start_probe(max(1.0, duration_s - t_loop - 0.2))
            window = CpuWindow()  # (this test's own tree: the loop, the probe, eha run, pytest)
            probe_out = probe_result(probe, timeout)
            probe_out.update(window.result())
        assert proc.stdout is not None
        out = proc.stdout.read()
        rc = proc.wait(max(1.0, timeout - (time.monotonic() - t_start)))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    reader.join(10)
    if probe is None:
        probe_out = {'missed_fraction': float('nan'), 'cores': 0.0, 'cap_cores': 0.0,
                     'others_cores': 0.0}
    return rc, out, ''.join(err), probe_out


def loop_ns(n: int = 300_000, runs: int = 5) -> float:
    """ns per iteration of ``for i in range(n): s += i`` in a function, best of ``runs``:
    the measure of Python speed ``robot-class`` uses (110 ns on its reference robot
    computer, 37 ns on this VM when it is quiet); the one ``eha bench`` reports."""
    from eha_control.cli.bench import python_loop_ns

    return python_loop_ns(n, runs)


def loop_ns_fresh() -> float:
    """``loop_ns`` in a fresh interpreter (as ``eha bench`` measures its pure figures)."""
    code = ('import sys; sys.path.insert(0, %r); import realtime_util as r; '
            'print(r.loop_ns())' % str(HERE))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, check=True, env={**os.environ, 'PYTHONPATH': ''})
    return float(out.stdout.strip())


def sim_diagnostics(msgs: list[Any], hardware_id: str = 'eha_sim') -> list[dict[str, str]]:
    """The plant node's ``/diagnostics`` values (its loop summary), oldest first."""
    out = []
    for m in msgs:
        for st in m.status:
            if st.hardware_id == hardware_id:
                out.append({kv.key: kv.value for kv in st.values})
    return out
