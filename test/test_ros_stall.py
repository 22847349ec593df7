"""Stalls, with commands as horizons: real node processes in real time, the default loop
(5 samples per message, horizons of 16 from 4 samples after each message, a 10 ms watchdog).

* A stalled **controller** (SIGSTOP shorter than what a horizon covers): the plant rides on
  the horizon it holds, so no sample goes uncovered, and the run tracks as an unstalled one.
* A stalled **plant** process (SIGSTOP for 150 ms, as a VM or a driver's host can stall): the
  sim plays the device, whose clock does not stall with its host, so every sample is still
  measured and published; the samples slept through get what the device would have applied
  (the horizon's elements while one covers them, then 0 A, latched, counted uncovered).

The numbers are the sim's own summary and what it published (``applied_current``)."""

from __future__ import annotations

import json
import os
import signal
import time
import warnings

import pytest

from ros_util import (MODULES, REPO, Listener, params_with, samples_at_least, series_points,
                      start_nodes, stop_all, write_params)

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

from eha_msgs_py import contract as C  # noqa: E402
from realtime_util import CpuWindow, RealtimeNotJudged, machine_can_run_the_loop  # noqa: E402

DURATION_S = 2.5
DT_NS = 1_000_000


def _run(tmp_path, domain, stall):
    """One run of the default configuration; ``stall(procs, lis)`` is called once the loop
    has settled.  Returns the sim's summary, the applied currents by sample, the CPU window."""
    values = params_with(('eha_sim.seed=4',), base=REPO / 'config' / 'eha.yaml')
    tmp_path.mkdir(parents=True, exist_ok=True)
    pf = write_params(tmp_path / 'p.yaml', values)
    summary = tmp_path / 'summary.json'
    sim_args = ['-p', f'duration:={DURATION_S}', '-p', 'wait_for_subscribers:=1',
                '-p', f'summary_file:={summary}']
    with Listener(domain, [C.GROUND_TRUTH, C.APPLIED_CURRENT]) as lis:
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=False,
                            extra={'eha_sim': sim_args})
        try:
            # 0.8 s of samples (counted by sample: messages carry observation_samples each)
            lis.wait_until(C.GROUND_TRUTH.name, samples_at_least(800), timeout=60.0)
            window = CpuWindow()
            marks = stall(procs, lis) if stall else None
            end = time.monotonic() + 30.0
            while time.monotonic() < end and not summary.exists():
                time.sleep(0.1)
            time.sleep(0.5)
            applied = series_points(lis.get(C.APPLIED_CURRENT.name))
            truth = series_points(lis.get(C.GROUND_TRUTH.name))
            cpu = window.result()
        finally:
            codes = stop_all(procs)
    assert codes == {k: 0 for k in MODULES}, {k: p.output()[-2000:] for k, p in procs.items()}
    return json.loads(summary.read_text()), applied, truth, cpu, marks


def _stop_for(proc, seconds):
    t0 = time.time_ns()
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(proc.pid, signal.SIGCONT)
    return t0, time.time_ns()


def test_a_controller_stall_shorter_than_the_horizon_uncovers_nothing(tmp_path, domain):
    def stall(procs, lis):
        ctrl = procs['eha_controller'].proc
        out = []
        for _ in range(5):  # five stalls of 4 ms, 200 ms apart
            out.append(_stop_for(ctrl, 0.004))
            time.sleep(0.2)
        return out

    base, _, base_truth, cpu0, _ = _run(tmp_path / 'a', domain, None)
    s, applied, truth, cpu, marks = _run(tmp_path / 'b', domain, stall)
    planned = round(DURATION_S * 1000) + 1
    assert s['samples_published'] == planned and base['samples_published'] == planned
    print(json.dumps({'stalled': {k: s[k] for k in ('samples_fresh', 'samples_buffered',
                                                    'samples_uncovered', 'rtt_p99_s')},
                      'base': {k: base[k] for k in ('samples_fresh', 'samples_buffered',
                                                    'samples_uncovered', 'rtt_p99_s')}}))
    ok, why = machine_can_run_the_loop(cpu, need=1.0)
    ok0, why0 = machine_can_run_the_loop(cpu0, need=1.0)
    if not (ok and ok0):
        warnings.warn(RealtimeNotJudged(why or why0), stacklevel=1)
        return
    # the samples during and just after each stall rode on the horizon the plant held: the
    # stalls uncover no more than the unstalled run lost on its own, plus one trip (10
    # samples) of this shared machine's background (issue 11: the background counted
    # against the stall)
    uncovered_near = []
    for t_stop, t_cont in marks:
        near = [t for t, (_a, src) in applied.items()
                if t_stop - 5 * DT_NS <= t <= t_cont + 20 * DT_NS]
        assert near, (t_stop, t_cont)
        uncovered_near += [t for t in near if applied[t][1] not in (0.0, 1.0)]
    assert len(uncovered_near) <= base['samples_uncovered'] + 10, (
        len(uncovered_near), base['samples_uncovered'], uncovered_near[:5])
    assert s['rtt_max_s'] >= 0.004  # (the stalls were seen: a reply held up by one)


def test_a_plant_stall_is_lived_through_as_a_device_would(tmp_path, domain):
    stall_s = 0.15

    def stall(procs, lis):
        return _stop_for(procs['eha_sim'].proc, stall_s)

    s, applied, truth, cpu, (t_stop, t_cont) = _run(tmp_path, domain, stall)
    planned = round(DURATION_S * 1000) + 1
    assert s['done'] and s['samples_published'] == planned, s  # nothing skipped
    sources = ('fresh', 'buffered', 'uncovered', 'idle', 'safe')
    assert sum(s[f'samples_{n}'] for n in sources) == planned, s
    assert s['late_wakeups'] >= 1 and s['max_wakeup_lateness_s'] >= 0.1, s
    ok, why = machine_can_run_the_loop(cpu, need=1.0)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    assert sorted(applied) == sorted(truth) and len(applied) == planned  # all reached us
    inside = sorted(t for t in applied if t_stop + 15 * DT_NS <= t <= t_cont - DT_NS)
    # from 15 ms into the stall no horizon received before it covers a sample any more (the
    # newest was at most ~5 ms old then, it covers 10 ms): 0 A, uncovered, latched
    assert len(inside) >= 0.6 * stall_s * 1000
    assert all(applied[t] == (0.0, 2.0) for t in inside), [
        (t, applied[t]) for t in inside if applied[t] != (0.0, 2.0)][:5]
    assert s['samples_uncovered'] >= len(inside) and s['watchdog_trips'] >= 1
    # and it went on: the samples of the last half second were fresh again
    tail = [t for t in applied if t > max(applied) - 500 * DT_NS]
    assert sum(applied[t][1] == 0.0 for t in tail) > 0.6 * len(tail)
    assert max(abs(p[0]) for p in truth.values()) < 0.05  # within the stroke
