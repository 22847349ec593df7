"""A stalled plant process (SIGSTOP for 150 ms, as a VM or a hardware driver can stall):
the sim integrates through the periods it missed without publishing them, holding the
current it last wrote (as a device's output stage would: the node could not write anything
else), counts them as ``missed_samples`` and not as lost commands (a sample never published
has no command to lose), and the loop runs on to a complete, stable run.  (Whether its
watchdog trips once awake depends on whether the commands queued during the stall are taken
before the first tick: not asserted.)  Real node processes in real time; the numbers are the sim's own summary and
what it published."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from ros_util import (MODULES, STABLE_SETS, Listener, params_with,
                      start_nodes, stop_all, write_params)

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

from eha_msgs_py import contract as C  # noqa: E402

STALL_S = 0.15


def test_stalled_sim_counts_missed_samples_not_lost_commands(tmp_path, domain):
    # two samples of command delay: the loop itself loses (almost) nothing here, so what the
    # summary counts is the stall
    values = params_with(STABLE_SETS + ('eha_sim.command_delay=2',
                                        'eha_controller.delay_comp=2'))
    pf = write_params(tmp_path / 'p.yaml', values)
    summary = tmp_path / 'summary.json'
    sim_args = ['-p', 'duration:=2.5', '-p', 'wait_for_subscribers:=1',
                '-p', f'summary_file:={summary}']
    with Listener(domain, [C.GROUND_TRUTH, C.APPLIED_CURRENT]) as lis:
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=False,
                            extra={'eha_sim': sim_args})
        try:
            lis.wait_until(C.GROUND_TRUTH.name, lambda m: len(m) >= 800, timeout=60.0)
            probe = lis.node.create_publisher(C.VALVE_COMMAND.type, C.VALVE_COMMAND.name,
                                              C.VALVE_COMMAND.qos())
            sim = procs['eha_sim'].proc
            os.kill(sim.pid, signal.SIGSTOP)
            time.sleep(0.02)  # (what the sim published before it stopped has arrived)
            # a command for the newest sample, sent while the sim sleeps: once it is awake
            # that sample is still its newest, but the command is 130 ms old by the clock
            newest = max(C.time_to_ns(m.header.stamp)
                         for m in list(lis.messages[C.GROUND_TRUTH.name]))
            probe.publish(C.make_command(newest, 'eha_joint', 0.0))
            time.sleep(STALL_S - 0.02)
            os.kill(sim.pid, signal.SIGCONT)
            end = time.monotonic() + 30.0
            while time.monotonic() < end and not summary.exists():
                time.sleep(0.1)
            time.sleep(0.3)
            truth = list(lis.messages.get(C.GROUND_TRUTH.name, []))
            applied = list(lis.messages.get(C.APPLIED_CURRENT.name, []))
        finally:
            codes = stop_all(procs)
    assert codes == {k: 0 for k in MODULES}, {k: p.output()[-2000:] for k, p in procs.items()}
    s = json.loads(summary.read_text())
    assert s['done'] and s['missed_samples'] >= 0.6 * STALL_S * 1000, s
    # the probe (and whatever the controller sent meanwhile) was refused as stale by the
    # clock, though its sample was the newest published one when the sim woke up
    assert s['rejected_stale'] >= 1, s
    # before the fix every missed sample was also a "lost command"
    assert s['lost_commands'] < 0.25 * s['missed_samples'], s
    # the published samples are the planned ones minus the missed ones
    assert s['samples'] == 2501 - s['missed_samples'], s
    x1 = [m.position[0] for m in truth]
    assert max(abs(v) for v in x1) < 0.05, 'the loop stayed within the stroke'
    # the missed intervals (applied_current published, joint_states not) held the current
    # written just before them
    dt_ns = round(1e9 / values['eha_sim']['rate_hz'])
    published = {C.time_to_ns(m.header.stamp) for m in truth}
    amps = {C.time_to_ns(m.header.stamp): m.effort[0] for m in applied}
    t0 = min(amps)
    missed = {t for t in amps if t not in published and t > t0}
    assert len(missed) >= 0.6 * STALL_S * 1000, (len(missed), s['missed_samples'])
    for start in sorted(t for t in missed if t - dt_ns not in missed):
        before, t = amps[start - dt_ns], start
        while t in missed:
            assert amps[t] == before, (start, t, before, amps[t])
            t += dt_ns
