"""Clock independence (issue 13): the plant's clock 0.5 s ahead of or behind the controller's.

Three runs of the same two commands a user types on two hosts, ``eha run --only plant`` and
``eha run --only control --no-record`` (3 s, config/eha.yaml, seed 3): first with one clock,
then with the plant side under libfaketime (``LD_PRELOAD=libfaketime.so.1 FAKETIME=+0.5s``,
then ``-0.5s``).  libfaketime shifts ``CLOCK_REALTIME`` (the plant's ROS clock, so every
sample stamp) and, left at its default, ``CLOCK_MONOTONIC`` too (it jumps to the faked
realtime value).  The monotonic clock is left faked on purpose: two real hosts' monotonic
clocks are unrelated as well, and the plant's sample clock and receipt times are monotonic;
a check that compared them across processes would break here.  Both sides use UDP only
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``): two hosts share no memory, and Fast DDS's shared
memory transport keeps its own steady-clock bookkeeping between processes.

Machine-independent, always asserted: both sides complete, every planned sample published,
the reference node sees the plant's clock shifted by the offset (its ``/diagnostics``), no
command refused for any reason a clock could cause (off the grid, future, another session:
only ``stale``, which the load of this shared VM causes in every run alike), one commander.
What the machine decides (uncovered samples, stale commands, the RMS, a stable loop) is
compared with the run without offset, and judged only when the grid probe shows the machine
left the loop its cores (``realtime_util``); otherwise the test warns
(``RealtimeNotJudged``) with the figures.
"""

from __future__ import annotations

import json
import warnings

import pytest

from realtime_util import (CpuWindow, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop, probe_result, start_probe)
from two_hosts_util import FAKETIME_LIB, claim_domain, faketime_why_not, run_sides, side_env

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.slow]

DURATION = 3.0
PLANNED = round(DURATION * 1000.0) + 1
#: what a clock offset could make the plant refuse; 'stale' is judged by sample index
CLOCK_REASONS = ('off_grid', 'future', 'malformed', 'foreign_session', 'before_start')


def _run(domain: int, offset: str | None) -> dict:
    env = side_env(domain, udp_only=True)
    prefix = ([] if offset is None else
              ['env', f'LD_PRELOAD={FAKETIME_LIB}', f'FAKETIME={offset}'])
    probe = {}

    def during(running):
        # the probe beside the loop: from its first progress line to the end of the run
        if running.looping.wait(90.0):
            p = start_probe(DURATION - 1.2)
            window = CpuWindow()
            probe.update(probe_result(p, 60.0))
            probe.update(window.result())

    args = ['--duration', str(DURATION), '--seed', '3']
    pair = run_sides(args, [*args, '--no-record'], plant_env=env, control_env=env,
                     plant_prefix=prefix, timeout=120.0, during=during)
    return {'pair': pair, 'probe': probe, 'offset': offset}


def _figures(r: dict) -> dict:
    p, c = r['pair'].plant, r['pair'].control
    return {'offset': r['offset'], 'rms_e1_m': c.get('rms_e1_m'),
            'samples_published': p.get('samples_published'),
            'samples_uncovered': p.get('samples_uncovered'),
            'samples_buffered': p.get('samples_buffered'),
            'rtt_p50_s': p.get('rtt_p50_s'), 'rtt_p99_s': p.get('rtt_p99_s'),
            'rejected': {k: v for k, v in p.result.items() if k.startswith('rejected_')},
            'plant_clock_ahead_s': (c.get('reference') or {}).get('plant_clock_ahead_s'),
            'probe_missed_fraction': r['probe'].get('missed_fraction'),
            'probe_free_cores': (None if not r['probe'] else
                                 min(r['probe']['cap_cores'],
                                     r['probe']['cores'] - r['probe']['others_cores']))}


def test_the_loop_tracks_with_the_plant_clock_shifted():
    why = faketime_why_not()
    if why:
        pytest.skip(f'libfaketime: {why} (make test-tools installs it)')
    runs = []
    with claim_domain() as domain:
        for offset in (None, '+0.5s', '-0.5s'):
            runs.append(_run(domain, offset))
    figures = [_figures(r) for r in runs]
    print(json.dumps(figures, indent=1))
    for r, f in zip(runs, figures):
        p, c = r['pair'].plant, r['pair'].control
        where = f'offset {r["offset"]}: {f}'
        assert p.rc == 0 and c.rc == 0, (p.why(), c.why(), where)
        assert p.get('status') == c.get('status') == 'complete', where
        assert p.get('samples_published') == PLANNED, where
        assert c.get('samples_published') == PLANNED, where  # (from the plant's /diagnostics)
        assert not any(f['rejected'].get(f'rejected_{k}') for k in CLOCK_REASONS), where
        assert p.get('commander_changes') == 1, where
        assert c.get('rms_e1_m') is not None, where
        shift = {None: 0.0, '+0.5s': 0.5, '-0.5s': -0.5}[r['offset']]
        ahead = f['plant_clock_ahead_s']
        assert ahead is not None and abs(ahead - shift) < 0.05, where  # the clocks do differ
    base = figures[0]
    judged = [machine_can_run_the_loop(r['probe']) for r in runs if r['probe']]
    if len(judged) < len(runs) or not all(ok for ok, _ in judged):
        why = '; '.join(w for ok, w in judged if not ok) or 'no probe result'
        warnings.warn(RealtimeNotJudged(f'{why}: {figures}'), stacklevel=1)
        return
    for r, f in zip(runs, figures):
        assert r['pair'].control.get('stable') is True, f
    for r, f in zip(runs[1:], figures[1:]):
        allowed = allowed_missed_fraction(r['probe']) * PLANNED
        where = f'offset {r["offset"]}: {f} against {base}'
        assert f['rejected'].get('rejected_total', 0) == 0, where  # every command accepted
        assert f['samples_uncovered'] <= base['samples_uncovered'] + allowed, where
        if f['samples_uncovered'] > base['samples_uncovered']:
            # a trip (0 A for ~10 ms) costs 50-300 um of RMS on its own: compare without one
            warnings.warn(RealtimeNotJudged(f'RMS not compared (a run tripped): {where}'),
                          stacklevel=1)
            continue
        assert f['rms_e1_m'] <= 3.0 * base['rms_e1_m'] + 20e-6, where
