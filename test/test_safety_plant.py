"""The plant node's safety layer in a real sim process (realtime), the test acting as the
controller: malformed/stale/future commands are rejected, counted and never applied (fuzz);
saturation, velocity limit and position soft limit on ``applied_current`` and
``/diagnostics``; the e-stop latches 0 A until ``estop_reset`` (refused while asserted)."""

from __future__ import annotations

import json
import math
import time

import pytest

from ros_util import poll, series_points
from safety_util import (REPO, STABLE_SETS, Listener, Proc, Responder, diag_values,
                         params_with, write_params)

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

from eha_msgs_py import contract as C  # noqa: E402

DOMAIN = 52
JOINT = 'eha_joint'
DT_NS = 1_000_000


def _horizon(answered_ns, names, efforts, offsets=None):
    """A ``valve_command`` with ``efforts[i]`` (a list per point) at ``offsets[i]``."""
    m = C.make_horizon(max(0, answered_ns), JOINT, [])
    m.joint_names = list(names)
    offsets = offsets if offsets is not None else [(i + 1) * DT_NS for i in range(len(efforts))]
    m.points = [C._point(effort=e, off_ns=o) for e, o in zip(efforts, offsets)]
    return m


def fuzz_messages(latest_ns):
    """(kind, message) with a large current in every malformed form."""
    u = [[0.04]] * 16
    return [
        ('nan', _horizon(latest_ns, [JOINT], [[math.nan]] + u[1:])),
        ('inf', _horizon(latest_ns, [JOINT], u[1:] + [[math.inf]])),
        ('-inf', _horizon(latest_ns, [JOINT], [[-math.inf]] * 16)),
        ('no points', _horizon(latest_ns, [JOINT], [])),
        ('no effort', _horizon(latest_ns, [JOINT], [[]] * 16)),
        ('two efforts', _horizon(latest_ns, [JOINT], [[0.04, 0.04]] * 16)),
        ('unknown joint', _horizon(latest_ns, ['other_joint'], u)),
        ('no names', _horizon(latest_ns, [], u)),
        ('future', _horizon(latest_ns + 1000 * DT_NS, [JOINT], u)),
        # (ahead of any sample the plant can have published by the time it arrives, even
        # when this process lags the plant by a loaded machine's 250 ms)
        ('near future', _horizon(latest_ns + 250 * DT_NS, [JOINT], u)),
        ('far past', _horizon(latest_ns - 10_000_000_000, [JOINT], u)),
        ('stale', _horizon(latest_ns - 100 * DT_NS, [JOINT], u)),
        ('off grid', _horizon(latest_ns + 1, [JOINT], u)),
        ('zero stamp', _horizon(0, [JOINT], u)),
        ('answers itself', _horizon(latest_ns, [JOINT], u, [i * DT_NS for i in range(16)])),
        ('gap', _horizon(latest_ns, [JOINT], u, [(i + 1 + (i > 7)) * DT_NS
                                                   for i in range(16)])),
        ('off grid point', _horizon(latest_ns, [JOINT], u, [(i + 1) * DT_NS + 7
                                                              for i in range(16)])),
    ]


def _applied_since(lis, t_ns):
    """Currents of the applied_current samples received at or after ``t_ns``."""
    return [v[0] for v in series_points(m for t, m in lis.get(C.APPLIED_CURRENT.name)
                                        if t >= t_ns).values()]


def _wait_diag(lis, key, pred, timeout=5.0):
    end = time.monotonic() + timeout
    d = {}
    while time.monotonic() < end:
        d = diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_sim')
        if key in d and pred(d[key]):
            return d
        time.sleep(0.1)
    return d


def test_plant_safety_layer_fuzz_limits_estop(tmp_path):
    values = params_with(('eha_sim.seed=2',), base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    sim = Proc.node('eha_sim', 'eha_sim.ros.sim_node', pf, DOMAIN, tmp_path,
                    '-p', 'velocity_limit:=0.02', '-p', 'position_min:=-0.004',
                    '-p', f'summary_file:={tmp_path / "summary.json"}')
    report = {}
    try:
        with Listener(DOMAIN, [C.APPLIED_CURRENT, C.DIAGNOSTICS]) as lis:
            r = Responder(lis)
            estop = lis.publisher(C.ESTOP)
            end = time.monotonic() + 30
            while not lis.msgs(C.APPLIED_CURRENT.name) and time.monotonic() < end:
                time.sleep(0.05)
            assert lis.msgs(C.APPLIED_CURRENT.name), sim.output()[-2000:]

            # 1. fuzz: no valid command at all, every bad one with 0.04 A
            t0 = time.time_ns()
            sent = {}
            n_kinds = len(fuzz_messages(0))
            for _ in range(15):
                for i in range(n_kinds):  # stamps from the newest sample, just before sending
                    kind, msg = fuzz_messages(r.latest)[i]
                    r.pub.publish(msg)
                    sent[kind] = sent.get(kind, 0) + 1
                    time.sleep(0.003)
            n_sent = sum(sent.values())
            d = _wait_diag(lis, 'rejected_total', lambda v: int(v) >= n_sent)
            time.sleep(0.2)
            applied = _applied_since(lis, t0)
            assert applied and all(a == 0.0 for a in applied), 'a bad command was applied'
            assert int(d.get('rejected_total', -1)) == n_sent, (d, sent)
            assert sim.alive()
            report['fuzz_sent'] = n_sent
            report['fuzz_rejected'] = {k: v for k, v in d.items() if k.startswith('rejected')}

            # 2. saturation + velocity limit: -1 A asked, -0.05 A (i_max) or 0 A applied
            t1 = time.time_ns()
            r.u = -1.0
            time.sleep(0.25)
            a = _applied_since(lis, t1)
            assert min(a) == pytest.approx(-0.05) and max(a) <= 0.0
            d = _wait_diag(lis, 'velocity_limited', lambda v: int(v) > 0)
            assert int(d['saturated']) > 0 and int(d['velocity_limited']) > 0, d

            # 3. position soft limit: at x1 <= -4 mm a negative current is refused ...
            end = time.monotonic() + 10
            while r.x[0] > -0.0045 and time.monotonic() < end:
                time.sleep(0.02)
            r.u = -0.01
            time.sleep(0.2)
            t2 = time.time_ns()
            time.sleep(0.1)
            assert r.x[0] <= -0.004, r.x
            assert set(_applied_since(lis, t2)) == {0.0}
            d = _wait_diag(lis, 'position_limited', lambda v: int(v) > 0)
            assert int(d['position_limited']) > 0
            # ... and one driving back inside passes
            r.u = 0.002
            t3 = time.time_ns()  # (observations come 20 samples a message; a busy host)
            assert poll(lambda: 0.002 in _applied_since(lis, t3), 5.0)

            # 4. e-stop: latched 0 A, reset refused while asserted, then accepted
            r.u = 0.001
            estop.publish(C.ESTOP.type(data=True))
            time.sleep(0.2)
            t3 = time.time_ns()
            time.sleep(0.2)
            assert set(_applied_since(lis, t3)) == {0.0}
            res = lis.call(C.ESTOP_RESET)
            assert not res.success and 'asserted' in res.message
            estop.publish(C.ESTOP.type(data=False))
            time.sleep(0.2)
            t4 = time.time_ns()
            time.sleep(0.1)
            assert set(_applied_since(lis, t4)) == {0.0}, 'still latched after data=false'
            d = _wait_diag(lis, 'estop_latched', lambda v: v == 'True')
            assert d['safety_state'] == 'estop' and d['_level'] == '1', d  # WARN
            res = lis.call(C.ESTOP_RESET)
            assert res.success, res.message
            time.sleep(0.2)
            assert 0.001 in _applied_since(lis, time.time_ns() - 100_000_000)
            r.u = None
    finally:
        code = sim.stop()
    assert code == 0, sim.output()[-3000:]
    out = sim.output()
    assert 'Traceback' not in out and 'rejected valve_command' in out and 'E-STOP' in out
    summary = json.loads((tmp_path / 'summary.json').read_text())
    report.update({k: summary[k] for k in ('saturated', 'velocity_limited', 'position_limited',
                                           'samples_safe', 'watchdog_trips')})
    assert summary['samples_safe'] > 0, summary  # the e-stop's samples, counted by source
    print(json.dumps(report))


@pytest.mark.parametrize('rule,needle', [
    (('-p', 'position_min:=0.01', '-p', 'position_max:=0.0'), 'position_min'),
    (('-p', 'safe_current:=0.2'), 'safe_current'),
    (('-p', 'command_timeout:=0.0'), 'command_timeout'),
], ids=['limits-crossed', 'safe-current-above-i_max', 'timeout-out-of-range'])
def test_bad_safety_parameters_fail_at_start_up(tmp_path, rule, needle):
    pf = write_params(tmp_path / 'p.yaml', params_with(STABLE_SETS))
    p = Proc.node('eha_sim', 'eha_sim.ros.sim_node', pf, 53, tmp_path, *rule)
    try:
        code = p.proc.wait(30)
    finally:
        p.stop()
    assert code == 2, p.output()[-2000:]
    assert needle in p.output() and 'Traceback' not in p.output()


def test_driver_node_refuses_lockstep(tmp_path):
    pf = write_params(tmp_path / 'p.yaml', params_with(STABLE_SETS))
    p = Proc.node('eha_driver', 'eha_sim.ros.driver_node', pf, 53, tmp_path, lockstep=True)
    try:
        code = p.proc.wait(30)
    finally:
        p.stop()
    assert code == 2 and 'real time only' in p.output(), p.output()[-2000:]
