"""Realtime mode: ``eha run`` for a few seconds of wall-clock 1 kHz tracks the reference.

Timing on this shared 2-core VM is noisy, so the assertions are loose: the loop ran at
roughly its rate and tracked; the exact rate, lost commands and RTT are reported, not
asserted tightly (``eha run --json`` prints them)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ros_util import REPO, STABLE_SETS, params_with, ros_env, write_params

pytest.importorskip('rclpy')

DURATION = 3.0


def test_realtime_run_tracks(tmp_path):
    values = params_with(STABLE_SETS + ('eha_sim.seed=3',))
    pf = write_params(tmp_path / 'p.yaml', values)
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli', 'run', '--params', str(pf),
                        '--mode', 'realtime', '--duration', str(DURATION), '--json'],
                       env=ros_env(24), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    print(json.dumps({k: m[k] for k in ('rate_hz', 'lost_commands', 'missed_samples',
                                         'rtt_p50_s', 'rtt_p99_s', 'rms_e1_m', 'cpu_percent')}))
    assert m['status'] == 'complete'
    assert 900.0 < m['rate_hz'] < 1100.0
    assert m['samples'] > 0.8 * DURATION * 1000
    # amplitude 15 mm (rms of the reference itself ~10.6 mm); offline with 1-3 samples of delay
    # this configuration gives 0.9-2.1 mm; lost commands on a loaded machine cost more
    assert m['rms_e1_m'] is not None and m['rms_e1_m'] < 8e-3
    assert m['stable'] or m['lost_commands'] > 0.1 * m['samples']
    assert m['rtt_p50_s'] < 0.02
    assert 'eha run:' in r.stderr and 'RMS e1' in r.stderr  # progress on stderr
