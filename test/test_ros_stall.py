"""A stalled plant process (SIGSTOP for 150 ms, as a VM or a hardware driver can stall):
the sim integrates through the periods it missed without publishing them, holding the
current it last wrote (as a device's output stage would: the node could not write anything
else), counts them as ``missed_samples`` and not as lost commands (a sample never published
has no command to lose), and the loop runs on to a complete, stable run.  (Whether its
watchdog trips once awake depends on whether the commands queued during the stall are taken
before the first tick: not asserted.)  Real node processes in real time; the numbers are the
sim's own summary, its /diagnostics and what it published.

A loaded machine makes the loop miss samples and lose commands of its own; the stall is judged
by what is stamped inside it and around it: its missed samples are those stamped inside it, and
its lost commands those of the samples published from 20 ms before it to 100 ms after it,
read sample by sample from the commands sent and the currents applied."""

from __future__ import annotations

import json
import os
import signal
import time
import warnings

import pytest

from ros_util import (MODULES, STABLE_SETS, Listener, params_with,
                      start_nodes, stop_all, write_params)

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

from eha_msgs_py import contract as C  # noqa: E402
from realtime_util import CpuWindow, RealtimeNotJudged, machine_can_run_the_loop  # noqa: E402

STALL_S = 0.15
DURATION_S = 2.5
STALL_AFTER_SAMPLES = 800  #: (the loop settled)


def test_stalled_sim_counts_missed_samples_not_lost_commands(tmp_path, domain):
    # two samples of command delay: the loop itself loses little here; what it loses and
    # misses anyway (a loaded machine) is told apart from the stall's by the samples' stamps
    values = params_with(STABLE_SETS + ('eha_sim.command_delay=2',
                                        'eha_controller.delay_comp=2'))
    pf = write_params(tmp_path / 'p.yaml', values)
    summary = tmp_path / 'summary.json'
    sim_args = ['-p', f'duration:={DURATION_S}', '-p', 'wait_for_subscribers:=1',
                '-p', f'summary_file:={summary}']
    with Listener(domain, [C.GROUND_TRUTH, C.APPLIED_CURRENT, C.VALVE_COMMAND]) as lis:
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=False,
                            extra={'eha_sim': sim_args})
        try:
            lis.wait_until(C.GROUND_TRUTH.name, lambda m: len(m) >= STALL_AFTER_SAMPLES,
                           timeout=60.0)
            window = CpuWindow()
            probe = lis.node.create_publisher(C.VALVE_COMMAND.type, C.VALVE_COMMAND.name,
                                              C.VALVE_COMMAND.qos())
            sim = procs['eha_sim'].proc
            t_stop = time.time_ns()
            os.kill(sim.pid, signal.SIGSTOP)
            time.sleep(0.02)  # (what the sim published before it stopped has arrived)
            # a command for the newest sample, sent while the sim sleeps: once it is awake
            # that sample is still its newest, but the command is 130 ms old by the clock
            newest = max(C.time_to_ns(m.header.stamp)
                         for m in list(lis.messages[C.GROUND_TRUTH.name]))
            probe.publish(C.make_command(newest, 'eha_joint', 0.0))
            time.sleep(STALL_S - 0.02)
            os.kill(sim.pid, signal.SIGCONT)
            t_cont = time.time_ns()
            end = time.monotonic() + 30.0
            while time.monotonic() < end and not summary.exists():
                time.sleep(0.1)
            time.sleep(0.3)
            truth = list(lis.messages.get(C.GROUND_TRUTH.name, []))
            applied = list(lis.messages.get(C.APPLIED_CURRENT.name, []))
            commands = list(lis.messages.get(C.VALVE_COMMAND.name, []))
            cpu = window.result()
        finally:
            codes = stop_all(procs)
    assert codes == {k: 0 for k in MODULES}, {k: p.output()[-2000:] for k, p in procs.items()}
    s = json.loads(summary.read_text())
    assert s['done'], s
    # the probe (and whatever the controller sent meanwhile) was refused as stale by the
    # clock, though its sample was the newest published one when the sim woke up
    assert s['rejected_stale'] >= 1, s
    # the published samples are the planned ones minus the missed ones
    planned = round(DURATION_S * values['eha_sim']['rate_hz']) + 1
    assert s['samples'] == planned - s['missed_samples'], s
    assert s['missed_samples'] >= 0.6 * STALL_S * 1000, s  # (the stall's, and the loop's own)
    # what follows reads the stall from what the listener (this process) received: it needs
    # a machine that runs the loop at all, the three nodes and the listener, ~1 core
    # (robot-class at 0.69 cores missed 77 % of the run, and the listener fell behind its
    # writers' history; at 0.9 free cores one run here left the stroke, lost commands
    # piling up); the accounting above holds anyway
    ok, why = machine_can_run_the_loop(cpu, need=1.0)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    x1 = [m.position[0] for m in truth]
    assert max(abs(v) for v in x1) < 0.05, 'the loop stayed within the stroke'

    # the missed intervals (applied_current published, joint_states not), and those of the
    # stall: stamped between the SIGSTOP and the SIGCONT (+ one period of slack each side)
    dt_ns = round(1e9 / values['eha_sim']['rate_hz'])
    published = {C.time_to_ns(m.header.stamp) for m in truth}
    amps = {C.time_to_ns(m.header.stamp): m.effort[0] for m in applied}
    t0 = min(amps)
    missed = {t for t in amps if t not in published and t > t0}
    in_stall = {t for t in missed if t_stop - dt_ns <= t <= t_cont + dt_ns}
    # a 150 ms stall is ~150 missed samples of its own (before: the summary's total, which
    # counted the loop's background misses for the stall)
    assert len(in_stall) >= 0.6 * STALL_S * 1000, (len(in_stall), len(missed), s)
    assert len(missed) <= s['missed_samples'], (len(missed), s)  # (all reached the listener)
    # they held the current written just before them
    for start in sorted(t for t in missed if t - dt_ns not in missed):
        before_amps, t = amps[start - dt_ns], start
        while t in missed:
            assert amps[t] == before_amps, (start, t, before_amps, amps[t])
            t += dt_ns

    # lost commands: before the fix every missed sample was also one.  Counted sample by
    # sample around the stall, from what was published (the summary's total mixes in the
    # loop's own loss on a loaded machine, which the old bound counted against the stall):
    # the command for sample j acts over interval j + d; if it was lost, the plant held an
    # older command there, so the current applied differs from every command sent for j
    # (0 A is the watchdog, which may trip once the sim is awake: not a lost command)
    d = values['eha_sim']['command_delay']
    sent: dict[int, set[float]] = {}
    for m in commands:  # (the controller's, and the probe's 0 A for one sample)
        sent.setdefault(C.time_to_ns(m.header.stamp), set()).add(m.effort[0])
    first = min(sent)

    i_max = values['eha_sim']['i_max']

    def lost(t: int) -> bool:
        a = amps[t + d * dt_ns]
        return a not in sent[t] and a != 0.0 and abs(a) != i_max  # (0 A / i_max: safety)

    # (a sample is judged when its command and the current of its interval reached the
    # listener, and that interval was a tick's, not one slept through, whose current is the
    # one held: one it did not see is not counted either way)
    judged = [t for t in sorted(published) if t >= first and t + d * dt_ns in amps
              and t + d * dt_ns in published and t in sent]
    lost_all = [t for t in judged if lost(t)]
    near = [t for t in judged if t_stop - 20_000_000 <= t <= t_cont + 100_000_000]
    unseen = s['samples'] - len(judged)
    print(json.dumps({'missed_in_stall': len(in_stall), 'missed_total': s['missed_samples'],
                      'lost_total': s['lost_commands'], 'lost_seen': len(lost_all),
                      'published': s['samples'], 'judged': len(judged), 'unseen': unseen,
                      'lost_within_100ms_of_the_stall': sum(map(lost, near))}))
    assert len(judged) >= 0.5 * s['samples'], (len(judged), s)  # (the listener saw most)
    # the sim's count is of published samples: it does not count the missed ones again
    # (the old bug: every missed sample, here 250-460 of them, more than the currents show;
    # before, lost < 0.25 * missed_samples, which the loop's own loss on a loaded machine
    # broke: 347 lost beside 458 missed in one run here).  The samples the listener could
    # not judge may all be lost.
    assert s['lost_commands'] <= len(lost_all) + unseen + 0.25 * len(in_stall), (
        len(lost_all), unseen, s)
