"""Realtime mode: ``eha run`` for a few seconds of wall-clock 1 kHz tracks the reference.

What does not depend on the machine is asserted tightly: the sim publishes every planned
sample (a late wake-up publishes more messages at once; none is lost), keeps the 1 kHz grid
(planned samples over its wall time), every sample's current is accounted for by its source,
and the exit code and JSON are complete.  What the machine decides (how many samples a
fresh command covered) is judged against a probe process sleeping to the same grid in the
same run (``realtime_util``), and only when the machine left the loop the cores it needs."""

from __future__ import annotations

import json
import warnings

import pytest

from realtime_util import (PACING_TOL, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop, run_with_probe)
from ros_util import REPO, eha_run_cmd, ros_env

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

DURATION = 3.0


def test_realtime_run_tracks(tmp_path, domain):
    """The default configuration (the shipped design, 5 samples per message, horizons of 16),
    without the recorder: the offline run of it gives 4.6 um RMS e1."""
    rc, out, err, probe = run_with_probe(
        eha_run_cmd('--mode', 'realtime', '--duration', str(DURATION), '--no-record',
                    '--json', '--seed', '3'), env=ros_env(domain), cwd=REPO, duration_s=DURATION)
    assert rc == 0, err[-3000:]
    m = json.loads(out)
    print(json.dumps({'probe': probe, **{k: m[k] for k in (
        'rate_hz', 'samples_published', 'samples_fresh', 'samples_buffered',
        'samples_uncovered', 'rtt_p50_s', 'rtt_p99_s', 'rms_e1_m', 'cpu_percent_total',
        'first_sample_s')}}))
    assert m['status'] == 'complete'
    planned = round(DURATION * 1000.0) + 1
    assert m['samples_planned'] == m['samples_published'] == planned, m
    sources = ('fresh', 'buffered', 'uncovered', 'idle', 'safe')
    assert sum(m[f'samples_{s}'] for s in sources) == planned, m  # each sample accounted for
    assert m['samples_safe'] == 0 and m['samples_idle'] < 50
    # the grid is kept whatever the machine does: the published samples over the sim's wall
    # time from its first message to its last, within 1.5 %
    assert abs(m['rate_hz'] - 1000.0) <= PACING_TOL * 1000.0, m
    assert 'eha run:' in err and 'samples/s' in err  # progress on stderr
    assert m['rms_e1_m'] is not None and m['samples'] > 0.9 * planned, m
    assert m['cpu_percent_total'] is not None and m['first_sample_s'] is not None
    ok, why = machine_can_run_the_loop(probe)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    # what the machine decides: uncovered samples (the watchdog's 0 A), against the probe's
    # missed periods in the same run
    allowed = allowed_missed_fraction(probe)
    assert m['samples_uncovered'] <= allowed * planned, (m['samples_uncovered'], allowed, probe)
    assert m['rms_e1_m'] < 50e-6, m  # 10x the offline run: tracks
    assert m['rtt_p50_s'] < 0.004  # inside the 4-sample deadline, mostly
