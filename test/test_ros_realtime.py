"""Realtime mode: ``eha run`` for a few seconds of wall-clock 1 kHz tracks the reference.

Timing on this shared 2-core VM is noisy, so the assertions are loose: the loop ran at
roughly its rate and tracked; the exact rate, lost commands and RTT are reported, not
asserted tightly (``eha run --json`` prints them)."""

from __future__ import annotations

import json
import subprocess

import pytest

from ros_util import (REPO, STABLE_SETS, eha_run_cmd, params_with,
                      ros_env, write_params)

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

DURATION = 3.0


def test_realtime_run_tracks(tmp_path, domain):
    # a 10 mm smooth step: not moving would give an RMS error of 9.5 mm, offline with 1-3
    # samples of delay this configuration gives 0.5-1.5 mm
    values = params_with(STABLE_SETS + ('eha_sim.seed=3', 'eha_reference.profile=step'))
    pf = write_params(tmp_path / 'p.yaml', values)
    r = subprocess.run(eha_run_cmd('--params', str(pf), '--mode', 'realtime',
                                   '--duration', str(DURATION), '--json'),
                       env=ros_env(domain), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    print(json.dumps({k: m[k] for k in ('rate_hz', 'lost_commands', 'missed_samples',
                                         'rtt_p50_s', 'rtt_p99_s', 'rms_e1_m', 'cpu_percent')}))
    assert m['status'] == 'complete'
    assert 900.0 < m['rate_hz'] < 1100.0
    assert m['samples'] > 0.8 * DURATION * 1000
    assert m['rms_e1_m'] is not None and m['rms_e1_m'] < 4e-3, m  # tracks (loose: lost commands)
    assert m['stable'] or m['lost_commands'] > 0.1 * m['samples'], m
    assert m['rtt_p50_s'] < 0.02
    assert 'eha run:' in r.stderr and 'RMS e1' in r.stderr  # progress on stderr
