"""Command watchdog in real processes: ``eha run`` (realtime, recording) with the controller
killed by SIGKILL mid-run.  From the bag: the plant applies 0 A within 6 ms of the last command
it received (+ the tick granularity), latched to the end; the position drift stays bounded;
``eha run`` keeps the plant and the recorder running, names the dead node, exits 1.

``plant_frozen``: the plant process is SIGSTOPped 5 ms before the kill and continued 30 ms
after it, so the dead controller's last commands sit in its queue while the watchdog's
timeout passes.  Whether the first tick or those commands are taken first is up to the
executor; either way the trip must latch (a command sent before a trip does not clear it;
a CI run caught the current coming back for one sample when it did)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from safety_util import REPO, STABLE_SETS, children, env, params_with, write_params

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

from eha_msgs_py import contract as C  # noqa: E402

DOMAIN = 51
DURATION = 4.0


def _bag_messages(bag, topics):
    from rclpy.serialization import deserialize_message

    from eha_control.bag import open_messages

    def norm(name):
        return '/' + name.lstrip('/')

    it, _info = open_messages(bag, [norm(t) for t in topics])
    types = {norm(t.name): t.type for t in C.TOPICS}
    out = {t: [] for t in topics}
    back = {norm(t): t for t in topics}
    for topic, _msgtype, log_ns, raw in it:
        out[back[topic]].append((log_ns, deserialize_message(bytes(raw), types[topic])))
    return out


@pytest.mark.parametrize('plant_frozen', [False, True], ids=['kill', 'kill_plant_frozen'])
def test_sigkill_controller_watchdog_zero_current_from_bag(tmp_path, plant_frozen):
    values = params_with(STABLE_SETS + ('eha_sim.seed=5', 'eha_reference.profile=step'))
    pf = write_params(tmp_path / 'p.yaml', values)
    bag = tmp_path / 'bag'
    logs = tmp_path / 'logs'
    cmd = [sys.executable, '-m', 'eha_control.cli.main', 'run', '--params', str(pf), '--mode',
           'realtime', '--duration', str(DURATION), '--bag', str(bag), '--log-dir', str(logs),
           '--json']
    proc = subprocess.Popen(cmd, env=env(DOMAIN), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    killed_at = None
    try:
        seen = ''
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:  # until the loop runs: 't = 0.5 s' or later
            line = proc.stderr.readline()
            if not line:
                break
            seen += line
            got = re.search(r't = +([0-9.]+) s', line)
            if got and float(got.group(1)) >= 0.5:
                break
        time.sleep(0.7)  # the step is done (0.2-0.5 s): holding 10 mm against the load
        kids = children(proc.pid)
        ctrl = [pid for pid, c in kids.items() if 'controller_node' in c]
        sim = [pid for pid, c in kids.items() if 'sim_node' in c]
        assert len(ctrl) == 1 and len(sim) == 1, (kids, seen)
        if plant_frozen:
            os.kill(sim[0], signal.SIGSTOP)
            time.sleep(0.005)
        os.kill(ctrl[0], signal.SIGKILL)
        killed_at = time.time_ns()
        if plant_frozen:
            time.sleep(0.030)
            os.kill(sim[0], signal.SIGCONT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    err = seen + err
    assert proc.returncode == 1, err[-3000:]
    assert 'eha_controller died' in err, err[-3000:]
    result = json.loads(out)
    assert result['died'] == ['eha_controller'], result
    assert result['exit_codes']['eha_sim'] == 0 and result['exit_codes']['eha_recorder'] == 0
    # the CPU window (wall_s) ends with the loop, not after the 2 s eha run then waits for a
    # monitor that cannot catch up (no controller_state after the kill)
    assert DURATION - 0.5 < result['wall_s'] < DURATION + 1.0, result['wall_s']
    summary = json.loads((logs / 'sim_summary.json').read_text())
    assert summary['done'] and summary['watchdog_trips'] >= 1
    assert summary['watchdog_tripped'] and summary['safety_state'] == 'watchdog'
    # no controller_state after the kill, so the monitor never catches up and says so, with
    # what the sim published: the planned samples less those a frozen plant never published
    said = re.findall(r'of (\d+) seen \((\d+) published\)', err)
    assert said, err[-3000:]
    assert int(said[-1][1]) == summary['samples'], (said, summary)
    if plant_frozen:
        assert summary['missed_samples'] >= 20, summary

    m = _bag_messages(bag, [C.VALVE_COMMAND.name, C.APPLIED_CURRENT.name, C.GROUND_TRUTH.name,
                            C.JOINT_STATES.name])
    cmds = m[C.VALVE_COMMAND.name]
    applied = sorted((C.time_to_ns(a.header.stamp), a.effort[0])
                     for _, a in m[C.APPLIED_CURRENT.name])
    assert cmds and applied
    last_stamp = max(C.time_to_ns(c.header.stamp) for _, c in cmds)
    # the last command the plant took (its summary) and the trip after it.  Under load a trip
    # can also come and go before the kill (commands later than command_timeout), so the
    # latch is judged from the final trip, which must come after the last command taken
    taken, t_zero = summary['last_command_sample_ns'], summary['last_trip_sample_ns']
    assert taken is not None and t_zero is not None and taken < t_zero, summary
    assert taken <= last_stamp, (taken, last_stamp)  # (later ones were refused as stale)
    last_log = min(log for log, c in cmds if C.time_to_ns(c.header.stamp) == taken)
    assert killed_at - 0.5e9 < last_log < killed_at + 0.5e9  # the commands stopped at the kill
    after = [(s, u) for s, u in applied if s >= t_zero]
    assert after and after[0] == (t_zero, 0.0), after[:3]
    back = [(s, u) for s, u in after if u != 0.0]
    assert not back, ('the watchdog latches until commands resume', back[:5], summary)
    # trip latency: first interval at 0 A minus the receipt of the last command (recorder
    # receive time, same host clock): 5 ms timeout + up to one 1 ms tick (+ loose slack for
    # this shared VM's scheduling)
    latency_s = (t_zero - last_log) * 1e-9
    sim_latency = summary['last_trip_latency_s']
    # drift over the rest of the run with the valve at 0 A
    truth = sorted((C.time_to_ns(g.header.stamp), g.position[0])
                   for _, g in m[C.GROUND_TRUTH.name])
    x_trip = [x for s, x in truth if s >= t_zero]
    drift = max(abs(x - x_trip[0]) for x in x_trip)
    held_s = (x_trip and (truth[-1][0] - t_zero) * 1e-9)
    print(json.dumps({'trip_latency_from_bag_s': latency_s, 'trip_latency_in_sim_s': sim_latency,
                      'zero_after_last_taken_s': (t_zero - taken) * 1e-9,
                      'max_tick_lateness_s': summary['max_tick_lateness_s'],
                      'commands_refused_after_last_taken': (last_stamp - taken) // 1_000_000,
                      'rejected_stale': summary.get('rejected_stale', 0),
                      'drift_m': drift, 'held_s': held_s,
                      'stale_after_trip': summary['stale_after_trip'],
                      'watchdog_trips': summary['watchdog_trips']}))
    if plant_frozen:  # latched (above); the trip latency depends on which came first
        assert held_s > 1.0 and drift < 1e-3, (held_s, drift)
        return
    # How the plant ran, seen from outside: the recorder's receipts of what the plant
    # published, from the bag, not from the code under test.  (Before, the bounds added the
    # sim's own max_tick_lateness_s over the whole run: a stall anywhere, or a wrong figure,
    # widened them.)  The trip comes at the first tick after the timeout, so at most the
    # timeout + the time since the tick before it after the last receipt.  A tick publishes
    # applied_current right after its check, so that time is the gap between the receipts of
    # the applied_current of the trip sample and of the sample the tick before published
    # (one period, or the length of a stall of the plant process, even one between its
    # publishing joint_states and its check).
    states = sorted((C.time_to_ns(js.header.stamp), log) for log, js in m[C.JOINT_STATES.name])
    stamps = [st for st, _ in states]
    assert t_zero in stamps, 'the trip sample is in the bag'
    i_trip = stamps.index(t_zero)
    applied_rx = {C.time_to_ns(a.header.stamp): log for log, a in m[C.APPLIED_CURRENT.name]}
    prev = stamps[i_trip - 1]
    gap_trip = max(applied_rx[t_zero] - applied_rx[prev], t_zero - prev) * 1e-9
    # around the last command: how late the plant was (receipt minus stamp), and the longest
    # it went without publishing, from 10 ms before that command to the trip
    window = [(st, log) for st, log in states[:i_trip + 1] if log >= last_log - 10_000_000]
    cmd_late = max(((log - st) * 1e-9 for st, log in window), default=0.0)
    gaps = [(b[1] - a[1]) * 1e-9 for a, b in zip(window, window[1:])]
    from eha_control.params.node_local import PLANT_EXTRAS

    timeout_s = values['eha_sim'].get('command_timeout', next(
        e.default for e in PLANT_EXTRAS if e.name == 'command_timeout'))
    dt = 1.0 / values['eha_sim']['rate_hz']
    print(json.dumps({'gap_before_trip_s': gap_trip, 'plant_late_near_last_command_s': cmd_late,
                      'longest_gap_near_last_command_s': max(gaps, default=0.0),
                      'command_timeout_s': timeout_s}))
    # at the plant (steady clock), + 1 ms for the two receipts' jitter and the tick's work
    # before its check
    assert sim_latency is not None and timeout_s <= sim_latency, summary
    assert sim_latency <= timeout_s + gap_trip + 0.001, (sim_latency, gap_trip, summary)
    # from the bag: t_zero is the trip sample's planned time, so the trip tick's lateness
    # cancels; what remains is how much later than the recorder the plant took the last
    # command, bounded by how late it was and how long it stalled around then
    assert latency_s <= timeout_s + max([dt, *gaps]) + cmd_late + 0.001, (
        latency_s, cmd_late, gaps and max(gaps), summary)
    assert held_s > 1.0
    assert drift < 1e-3, drift  # valve closed: the oil column holds the load (leakage only)
