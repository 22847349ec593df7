"""The contract's CDR writers and readers (``JointStateCdr``, ``TrajectoryCdr`` and the
series writers the nodes publish with) against rmw_fastrtps's own (de)serialiser: what they
write is the message, and what the readers read is what the message says."""

from __future__ import annotations

import math
import random

import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from eha_msgs_py import cdr

from eha_msgs_py import contract as C  # noqa: E402

STAMPS = (0, 1, 999_999_999, 1_000_000_000, 1_797_163_473_201_684_910, 2**31 * 10**9 - 1)


def _msg(stamp, names, pos, vel, eff, frame_id=''):
    m = JointState()
    m.header.stamp = C.ns_to_time(stamp)
    m.header.frame_id = frame_id
    m.name, m.position, m.velocity, m.effort = list(names), list(pos), list(vel), list(eff)
    return m


@pytest.mark.parametrize('seed', range(40))
def test_joint_state_cdr_is_the_message(seed):
    rng = random.Random(seed)
    names = [''.join(rng.choice('abcxyz_09') for _ in range(rng.randint(0, 9)))
             for _ in range(rng.randint(0, 4))]
    frame = rng.choice(['', 'base', 'x' * 7])
    ns = [rng.randint(0, 5) for _ in range(3)]
    vals = [[rng.uniform(-1e6, 1e6) for _ in range(n)] for n in ns]
    stamp = rng.choice(STAMPS)
    data = cdr.JointStateCdr(names, *ns, frame_id=frame).pack(stamp, *vals)
    assert isinstance(data, bytes)
    assert deserialize_message(data, JointState) == _msg(stamp, names, *vals, frame)
    # and rmw's bytes carry the same content: re-serialising the decoded message and
    # decoding that gives it back (rmw's padding bytes are uninitialised, not compared)
    assert deserialize_message(serialize_message(_msg(stamp, names, *vals, frame)),
                               JointState) == deserialize_message(data, JointState)


def _trajectory(stamp, frame, names, points):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectoryPoint

    m = JointTrajectory()
    m.header.stamp = C.ns_to_time(stamp)
    m.header.frame_id = frame
    m.joint_names = list(names)
    out = []
    for off, (p, v, a, e) in points:
        pt = JointTrajectoryPoint()
        pt.positions, pt.velocities, pt.accelerations, pt.effort = p, v, a, e
        pt.time_from_start = Duration(sec=off // 1_000_000_000, nanosec=off % 1_000_000_000)
        out.append(pt)
    m.points = out
    return m


@pytest.mark.parametrize('seed', range(30))
def test_trajectory_cdr_is_the_message(seed):
    rng = random.Random(seed)
    names = [''.join(rng.choice('abcxyz_09') for _ in range(rng.randint(0, 9)))
             for _ in range(rng.randint(1, 5))]
    frame = rng.choice(['', 'eha_controller-1234-5', 'x' * 7])
    widths = tuple(rng.choice([0, 1, len(names)]) for _ in range(4))
    n_points = rng.randint(0, 7)
    stamp = rng.choice(STAMPS)
    offsets = sorted(rng.randint(0, 3 * 10**9) for _ in range(n_points))
    values = [rng.uniform(-1e6, 1e6) for _ in range(n_points * sum(widths))]
    data = cdr.TrajectoryCdr(names, widths, n_points, frame).pack(stamp, values, offsets)
    pts, i = [], 0
    for off in offsets:
        fields = []
        for w in widths:
            fields.append(values[i:i + w])
            i += w
        pts.append((off, fields))
    want = _trajectory(stamp, frame, names, pts)
    assert deserialize_message(data, JointTrajectory) == want
    assert cdr.trajectory_span(data) == (stamp, n_points)
    got_stamp, got_frame, got_names, got_points = cdr.read_trajectory_cdr(
        serialize_message(want))
    assert (got_stamp, got_frame, got_names) == (stamp, frame, names)
    assert [(off, *[list(f) for f in fl]) for off, *fl in got_points] == [
        (off, *fields) for off, fields in pts]


def test_series_writers_and_readers_agree_with_the_make_functions():
    dt = 1_000_000
    for stamp in STAMPS[:-1]:
        rows = [(0.0123, -0.4, 2.5e3), (0.0124, -0.39, 2.6e3), (0.0125, -0.38, 2.7e3)]
        data = cdr.StateSeriesWriter('eha_joint').pack(
            stamp, [v for r in rows for v in r], [i * dt for i in range(3)])
        assert deserialize_message(data, JointTrajectory) == C.make_state_series(
            stamp, dt, 'eha_joint', rows)
        assert cdr.read_state_series_cdr(data, 'eha_joint') == [
            (stamp + i * dt, *r) for i, r in enumerate(rows)]
        currents = [(4 * dt, 0.01), (5 * dt, -0.02)]
        data = cdr.HorizonWriter('eha_joint', 'me').pack(stamp, [0.01, -0.02],
                                                         [4 * dt, 5 * dt])
        assert deserialize_message(data, JointTrajectory) == C.make_horizon(
            stamp, 'eha_joint', currents, 'me')
        assert cdr.read_horizon_cdr(data, 'eha_joint') == (
            stamp, 'me', [(stamp + off, u) for off, u in currents])
        vals = [1.5, -2.0, 3.25, 4.0, 5e-9, -6.0]
        data = cdr.SignalSeriesWriter(C.CONTROLLER_SIGNALS).pack(stamp, vals, [0])
        assert cdr.read_signal_series_cdr(data) == (
            [n for n, _ in C.CONTROLLER_SIGNALS], [(stamp, tuple(vals))])
        joint = deserialize_message(cdr.StateWriter('eha_joint').pack(stamp, *rows[0]),
                                    JointState)
        assert joint == C.make_state(stamp, 'eha_joint', *rows[0])
        clock = deserialize_message(cdr.clock_cdr(stamp), Clock)
        assert C.time_to_ns(clock.clock) == stamp


def test_writers_keep_non_finite_values_for_the_readers_to_reject():
    data = cdr.StateSeriesWriter('j').pack(5, [math.nan, 0.0, 0.0], [0])
    with pytest.raises(C.ContractError, match='non-finite'):
        cdr.read_state_series_cdr(data, 'j')
    data = cdr.HorizonWriter('j').pack(5, [math.inf], [1])
    with pytest.raises(C.ContractError, match='non-finite'):
        cdr.read_horizon_cdr(data, 'j')


def test_wrong_lengths_and_joints_are_refused_with_what_is_wrong():
    with pytest.raises(C.ContractError, match='2 values for position, of length 1'):
        cdr.JointStateCdr(['j'], 1, 0, 0).pack(0, (1.0, 2.0))
    with pytest.raises(C.ContractError, match='5 values and 1 offsets for 1 points of 6'):
        cdr.SignalSeriesWriter(C.CONTROLLER_SIGNALS).pack(0, [0.0] * 5, [0])
    data = cdr.StateSeriesWriter('other').pack(0, [0.0, 0.0, 0.0], [0])
    with pytest.raises(C.ContractError, match="joint 'j' not in"):
        cdr.read_state_series_cdr(data, 'j')
    with pytest.raises(C.ContractError, match='no points'):
        cdr.read_horizon_cdr(cdr.HorizonWriter('j').pack(0, [], []), 'j')
    with pytest.raises(C.ContractError, match='malformed CDR'):
        cdr.read_state_series_cdr(data[:20], 'other')


def test_check_stamp_age_and_future():
    """The clock check every node applies to incoming stamps (the plant to valve_command as
    well, in realtime: after its own 130 ms stall a command for what is still its newest
    sample is old by the clock)."""
    ms = 1_000_000
    now = 10_000 * ms
    assert C.check_stamp(now - 20 * ms, now, 'x', max_age_ns=20 * ms, future_ns=20 * ms) \
        == now - 20 * ms
    with pytest.raises(C.ContractError, match=r'130\.000 ms old'):
        C.check_stamp(now - 130 * ms, now, 'valve_command', max_age_ns=20 * ms,
                      future_ns=20 * ms)
    with pytest.raises(C.ContractError, match='in the future'):
        C.check_stamp(now + 21 * ms, now, 'x', max_age_ns=20 * ms, future_ns=20 * ms)
