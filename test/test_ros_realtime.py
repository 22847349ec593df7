"""Realtime mode: ``eha run`` for a few seconds of wall-clock 1 kHz tracks the reference.

What does not depend on the machine is asserted tightly: the sim publishes every planned
sample (a late wake-up publishes more messages at once; none is lost), keeps the 1 kHz grid
(planned samples over its wall time), every sample's current is accounted for by its source,
and the exit code and JSON are complete.  What the machine decides (how many samples a
fresh command covered) is judged against a probe process sleeping to the same grid in the
same run (``realtime_util``), and only when the machine left the loop the cores it needs."""

from __future__ import annotations

import json
import subprocess
import sys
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
    # idle: the samples before the first command the plant accepted (its first answer)
    assert m['samples_safe'] == 0 and m['samples_idle'] < 50, (err[-3000:], m)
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
    if m['samples_uncovered']:  # a trip costs 50-300 um of RMS on its own
        warnings.warn(RealtimeNotJudged(f'RMS not judged (a trip): {m["rms_e1_m"]}'),
                      stacklevel=1)
    else:
        assert m['rms_e1_m'] < 50e-6, m  # 10x the offline run: tracks
    assert m['rtt_p50_s'] < 0.004  # inside the 4-sample deadline, mostly


def test_observations_go_in_fewer_larger_messages(tmp_path, domain):
    """Realtime, recorded: the loop's own topics carry M = 5 samples per message, the
    observation topics ``observation_samples`` = 20 (the last one partial), and the bag
    still holds every sample of every series topic."""
    from eha_control.bag.run_data import load_run

    bag = tmp_path / 'bag'
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'run', '--mode',
                        'realtime', '--duration', '1.5', '--json', '--bag', str(bag)],
                       env=ros_env(domain), cwd=REPO, capture_output=True, text=True,
                       timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    assert m['status'] == 'complete' and m['bag_complete'] is True, m['missing_by_topic']
    series = load_run(bag).facts['series']
    n = m['samples_published']
    assert n == 1501
    for name in ('joint_state_series', 'applied_current', 'controller_state',
                 'sim/ground_truth'):
        assert series[name]['present'] == n and series[name]['missing'] == 0, (name, series)
    assert series['joint_state_series']['messages'] == -(-n // 5)
    for name in ('applied_current', 'sim/ground_truth'):  # the plant's: whole messages of 20
        assert series[name]['messages'] == -(-n // 20), (name, series[name])
    # the controller's: 20 per message while the series flow, a partial one at each pause
    assert -(-n // 20) <= series['controller_state']['messages'] < n // 10
