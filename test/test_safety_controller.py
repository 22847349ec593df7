"""The controller's input checks in real processes (controller + reference, realtime), the test
acting as the plant: malformed or badly stamped ``joint_state_series`` and ``reference``
messages are rejected, counted and never produce a command (fuzz); a lost state stream is
reported and the controller stops commanding, then resumes cleanly when states come back."""

from __future__ import annotations

import json
import math
import time

import pytest

from safety_util import STABLE_SETS, Listener, Proc, diag_values, params_with, write_params

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

from eha_msgs_py import contract as C  # noqa: E402

DOMAIN = 56
JOINT = 'eha_joint'


def _state(stamp_ns, names, pos, vel, eff, n=5):
    """A ``joint_state_series`` message of ``n`` samples (the same values in each)."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectoryPoint

    m = C.JointTrajectory()
    m.header.stamp = C.ns_to_time(max(0, stamp_ns))
    m.joint_names = list(names)
    pts = []
    for i in range(n):
        pt = JointTrajectoryPoint()
        pt.positions, pt.velocities, pt.effort = pos, vel, eff
        pt.time_from_start = Duration(nanosec=i * 1_000_000)
        pts.append(pt)
    m.points = pts
    return m


def bad_states(now):
    j = [JOINT]
    return [
        ('nan position', _state(now, j, [math.nan], [0.0], [0.0])),
        ('inf velocity', _state(now, j, [0.0], [math.inf], [0.0])),
        ('-inf effort', _state(now, j, [0.0], [0.0], [-math.inf])),
        ('short', _state(now, j, [0.0], [], [0.0])),
        ('long', _state(now, j, [0.0, 0.0], [0.0], [0.0])),
        ('unknown joint', _state(now, ['elbow'], [0.0], [0.0], [0.0])),
        ('no names', _state(now, [], [0.0], [0.0], [0.0])),
        ('no samples', _state(now, j, [0.0], [0.0], [0.0], n=0)),
        ('future', _state(now + 5_000_000_000, j, [0.0], [0.0], [0.0])),
        ('far past', _state(now - 10_000_000_000, j, [0.0], [0.0], [0.0])),
    ]


def bad_references(now):
    def traj(stamp, names, pts):
        m = C.make_reference(max(0, stamp), 1_000_000, JOINT, pts or [(0.0, 0.0, 0.0, 0.0)])
        m.joint_names = names
        return m

    j = [JOINT]
    short = traj(now, j, None)
    short.points[0].velocities = []
    return [
        ('nan', traj(now, j, [(math.nan, 0.0, 0.0, 0.0)])),
        ('inf jerk', traj(now, j, [(0.0, 0.0, 0.0, math.inf)])),
        ('unknown joint', traj(now, ['elbow'], None)),
        ('short point', short),
        ('future', traj(now + 10_000_000_000, j, [(0.03, 0.0, 0.0, 0.0)])),
        ('far past', traj(now - 10_000_000_000, j, [(0.03, 0.0, 0.0, 0.0)])),
    ]


def test_controller_input_fuzz_and_lost_states(tmp_path):
    values = params_with(STABLE_SETS + ('eha_reference.profile=constant',
                                        'eha_reference.position=0.002'))
    pf = write_params(tmp_path / 'p.yaml', values)
    procs = [Proc.node('eha_controller', 'eha_control.ros.controller_node', pf, DOMAIN, tmp_path),
             Proc.node('eha_reference', 'eha_control.ros.reference_node', pf, DOMAIN, tmp_path)]
    report = {}
    try:
        with Listener(DOMAIN, [C.VALVE_COMMAND, C.DIAGNOSTICS, C.REFERENCE]) as lis:
            pub = lis.publisher(C.JOINT_STATE_SERIES)
            pub_ref = lis.publisher(C.REFERENCE)
            end = time.monotonic() + 30
            while (pub.get_subscription_count() < 2 or pub_ref.get_subscription_count() < 1
                   or not lis.msgs(C.DIAGNOSTICS.name)) and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.5)

            def good_states(n, period=0.005):
                for _ in range(n):  # messages of 5 samples, one every 5 ms
                    now = time.time_ns()
                    pub.publish(C.make_state_series(now - now % 5_000_000, 1_000_000, JOINT,
                                                    [(0.0, 0.0, 0.0)] * 5))
                    time.sleep(period)

            good_states(60)  # the reference starts at the first state
            assert lis.wait_until(C.VALVE_COMMAND.name, lambda m: len(m) > 10, 10), \
                procs[0].output()[-2000:]
            time.sleep(0.3)

            # 1. fuzz joint_states and reference: no command from any of them
            n0 = len(lis.msgs(C.VALVE_COMMAND.name))
            sent_s, sent_r = 0, 0
            for _ in range(10):
                for _kind, m in bad_states(time.time_ns()):
                    pub.publish(m)
                    sent_s += 1
                    time.sleep(0.003)
                for _kind, m in bad_references(time.time_ns()):
                    pub_ref.publish(m)
                    sent_r += 1
                    time.sleep(0.003)
            time.sleep(0.5)
            assert len(lis.msgs(C.VALVE_COMMAND.name)) == n0, 'a bad state produced a command'

            def counts():
                d = diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_controller')
                s = sum(int(v) for k, v in d.items()
                        if k.startswith('rejected_joint_state_series'))
                r = sum(int(v) for k, v in d.items() if k.startswith('rejected_reference'))
                return s, r, d

            end = time.monotonic() + 5
            while counts()[:2] != (sent_s, sent_r) and time.monotonic() < end:
                time.sleep(0.1)
            s, r, d = counts()
            assert (s, r) == (sent_s, sent_r), d
            assert d['state_lost'] == 'True'  # no valid state during the fuzz: reported
            report['fuzz'] = {k: v for k, v in d.items() if k.startswith('rejected')}

            # 2. states come back: commands resume, finite and within i_max
            good_states(60)
            time.sleep(0.3)
            cmds = lis.msgs(C.VALVE_COMMAND.name)
            assert len(cmds) > n0 + 20
            assert all(math.isfinite(p.effort[0]) and abs(p.effort[0]) <= 0.05
                       for c in cmds for p in c.points)
            d = diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_controller')
            end = time.monotonic() + 3
            while d.get('state_lost') != 'False' and time.monotonic() < end:
                good_states(10)
                d = diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_controller')
            assert d['state_lost'] == 'False', d
            report['state_losses'] = d['state_losses']
            report['mL_hat_N'] = d['mL_hat_N']
            report['plan_time_max_s'] = d['plan_time_max_s']
    finally:
        codes = {p.name: p.stop() for p in procs}
    assert codes == {'eha_controller': 0, 'eha_reference': 0}
    out = procs[0].output()
    assert 'Traceback' not in out
    assert 'no valid joint_state_series for' in out and 'joint_state_series resumed' in out
    assert 'rejected joint_state_series' in out and 'rejected reference' in out
    print(json.dumps(report))


def test_reference_start_only_from_a_valid_state(tmp_path):
    """The reference profile's t = 0 is the first *valid* joint_state_series sample: a bad one
    (NaN, unknown joint, a stamp 100 s ahead or behind) cannot shift or start it."""
    pf = write_params(tmp_path / 'p.yaml', params_with(STABLE_SETS))
    ref = Proc.node('eha_reference', 'eha_control.ros.reference_node', pf, 57, tmp_path)
    try:
        with Listener(57, [C.REFERENCE]) as lis:
            pub = lis.publisher(C.JOINT_STATE_SERIES)
            end = time.monotonic() + 30
            while pub.get_subscription_count() < 1 and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.5)
            now = time.time_ns()
            for m in (_state(now, [JOINT], [math.nan], [0.0], [0.0]),
                      _state(now, ['elbow'], [0.0], [0.0], [0.0]),
                      _state(now, [JOINT], [0.0], [], [0.0]),
                      _state(now + 100_000_000_000, [JOINT], [0.0], [0.0], [0.0]),
                      _state(now - 100_000_000_000, [JOINT], [0.0], [0.0], [0.0])):
                pub.publish(m)
                time.sleep(0.02)
            time.sleep(0.5)
            assert not lis.msgs(C.REFERENCE.name), 'a bad state started the reference'
            good = time.time_ns()
            pub.publish(_state(good, [JOINT], [0.0], [0.0], [0.0]))
            refs = lis.wait_until(C.REFERENCE.name, lambda m: len(m) > 0, 10)
            assert refs and C.time_to_ns(refs[0].header.stamp) == good
    finally:
        code = ref.stop()
    assert code == 0
    assert ref.output().count('rejected joint_state_series') == 5, ref.output()[-2000:]
