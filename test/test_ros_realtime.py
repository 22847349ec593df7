"""Realtime mode: ``eha run`` for a few seconds of wall-clock 1 kHz tracks the reference.

The machine is measured beside the run (``realtime_util``): a probe process sleeping to the
same 1 kHz grid counts the periods this VM (and whatever else runs on it, or
``robot-class``'s CPU quota) made it miss, and the loop's missed samples are judged against
that baseline, not against a fixed rate.  What does not depend on the machine is asserted
tightly: the sim keeps the 1 kHz grid (planned samples over its wall time), tracks, and the
exit code and JSON are complete."""

from __future__ import annotations

import json
import warnings

import pytest

from realtime_util import (PACING_TOL, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop, run_with_probe)
from ros_util import REPO, STABLE_SETS, eha_run_cmd, params_with, ros_env, write_params

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

DURATION = 3.0


def test_realtime_run_tracks(tmp_path, domain):
    # a 10 mm smooth step: not moving would give an RMS error of 9.5 mm, offline with 1-3
    # samples of delay this configuration gives 0.5-1.5 mm
    values = params_with(STABLE_SETS + ('eha_sim.seed=3', 'eha_reference.profile=step'))
    pf = write_params(tmp_path / 'p.yaml', values)
    rc, out, err, probe = run_with_probe(
        eha_run_cmd('--params', str(pf), '--mode', 'realtime', '--duration', str(DURATION),
                    '--json'), env=ros_env(domain), cwd=REPO, duration_s=DURATION)
    assert rc == 0, err[-3000:]
    m = json.loads(out)
    print(json.dumps({'probe': probe, **{k: m[k] for k in (
        'rate_hz', 'sim_samples', 'missed_samples', 'lost_commands', 'samples', 'rtt_p50_s',
        'rtt_p99_s', 'rms_e1_m', 'cpu_percent')}}))
    assert m['status'] == 'complete'
    rate = values['eha_sim']['rate_hz']
    planned = m['sim_samples'] + m['missed_samples']
    assert planned == round(DURATION * rate) + 1, m  # every planned sample: published or missed
    # the grid is kept whatever the machine does: (planned - 1) samples over the sim's wall
    # time (published - 1) / rate_hz, within 1.5 % (the last sample comes at its planned time)
    pacing = (planned - 1) * m['rate_hz'] / (m['sim_samples'] - 1)
    assert abs(pacing - rate) <= PACING_TOL * rate, (pacing, m)
    assert m['rate_hz'] <= (1.0 + PACING_TOL) * rate
    assert 'eha run:' in err and 'RMS e1' in err  # progress on stderr
    assert m['rms_e1_m'] is not None and m['samples'] > 0
    ok, why = machine_can_run_the_loop(probe)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    # what the machine decides: the samples missed, against the probe's missed periods in
    # the same run (before: 900 < rate_hz < 1100, i.e. up to 10 % missed whatever the load)
    allowed = allowed_missed_fraction(probe)
    assert m['missed_samples'] <= allowed * planned, (m['missed_samples'], allowed, probe)
    assert m['samples'] > 0.8 * m['sim_samples'], m  # the monitor joined most of them
    assert m['rms_e1_m'] < 4e-3, m  # tracks (loose: lost commands)
    assert m['stable'] or m['lost_commands'] > 0.1 * m['samples'], m
    assert m['rtt_p50_s'] < 0.02
