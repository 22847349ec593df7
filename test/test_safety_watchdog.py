"""The device's watchdog in real processes: the controller killed by SIGKILL mid-run.

Judged from the sample stamps of what the plant published (``applied_current``: the current
of every sample and where it came from) against the newest command's receipt on the same
sample clock (the sim's summary): every sample more than ``command_timeout`` after that
receipt gets 0 A, uncovered (the watchdog trips within command_timeout + 1 sample), and stays
so to the end of the run (latched: nothing the dead controller sent before can clear it).

``plant_frozen``: the plant process is SIGSTOPped 5 ms before the kill and continued 30 ms
after it, so the dead controller's last commands sit in its queue while the timeout passes:
the device judges each sample at its own time, so the trip still comes on time and latches.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from ros_util import (MODULES, REPO, Listener, params_with, samples_at_least, series_points,
                      start_nodes, stop_all, write_params)

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

from eha_msgs_py import contract as C  # noqa: E402

DURATION = 3.0
DT_NS = 1_000_000


@pytest.mark.parametrize('plant_frozen', [False, True], ids=['kill', 'kill_plant_frozen'])
def test_sigkill_controller_zero_current_latched(tmp_path, plant_frozen, domain):
    values = params_with(('eha_sim.seed=5',), base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    summary = tmp_path / 'summary.json'
    sim_args = ['-p', f'duration:={DURATION}', '-p', 'wait_for_subscribers:=1',
                '-p', f'summary_file:={summary}', '-p', 'command_timeout:=0.01']
    with Listener(domain, [C.GROUND_TRUTH, C.APPLIED_CURRENT]) as lis:
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=False,
                            extra={'eha_sim': sim_args})
        try:
            # 1 s of samples (counted by sample: messages carry observation_samples each)
            lis.wait_until(C.GROUND_TRUTH.name, samples_at_least(1000), timeout=60.0)
            sim, ctrl = procs['eha_sim'].proc, procs['eha_controller'].proc
            if plant_frozen:
                os.kill(sim.pid, signal.SIGSTOP)
                time.sleep(0.005)
            os.kill(ctrl.pid, signal.SIGKILL)
            if plant_frozen:
                time.sleep(0.030)
                os.kill(sim.pid, signal.SIGCONT)
            end = time.monotonic() + 30.0
            while time.monotonic() < end and not summary.exists():
                time.sleep(0.1)
            time.sleep(0.5)
            applied = series_points(lis.get(C.APPLIED_CURRENT.name))
        finally:
            codes = stop_all(procs)
    assert codes['eha_sim'] == 0 and codes['eha_reference'] == 0, codes
    assert codes['eha_controller'] == -signal.SIGKILL
    s = json.loads(summary.read_text())
    assert s['done'] and s['samples_published'] == round(DURATION * 1000) + 1, s
    rx = s['last_command_rx_sample']
    assert rx is not None and s['watchdog_trips'] >= 1, s
    t0 = min(applied)
    by_k = {(t - t0) // DT_NS: v for t, v in applied.items()}
    assert len(by_k) == s['samples_published'], 'every sample reached the listener'
    # from command_timeout + 1 sample after the last receipt on: 0 A, uncovered, to the end
    first = int(rx) + 10 + 1
    tail = [k for k in sorted(by_k) if k >= first]
    assert tail and all(by_k[k] == (0.0, 2.0) for k in tail), [
        (k, by_k[k]) for k in tail if by_k[k] != (0.0, 2.0)][:5]
    # and the trip came no earlier than the horizon held allowed (the samples between the
    # last receipt and its timeout were covered or already tripping, never something else)
    trip = min(k for k in by_k if k > rx - 5 and by_k[k][1] == 2.0)
    print(json.dumps({'last_rx_sample': rx, 'first_uncovered_after': trip,
                      'latency_samples': trip - rx, 'watchdog_trips': s['watchdog_trips'],
                      'stale_after_trip': s['stale_after_trip']}))
    assert trip - rx <= 10 + 1, (trip, rx)
