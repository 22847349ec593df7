"""The contract's CDR writers (``JointStateCdr`` and the three fixed-shape writers the nodes
publish with) against rmw_fastrtps's own (de)serialiser: what they write is the message."""

from __future__ import annotations

import math
import random

import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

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


def test_state_command_signals_writers_match_the_make_functions():
    for stamp in STAMPS:
        x1, x2, f = 0.0123, -0.4, 2.5e3
        got = deserialize_message(cdr.StateWriter('eha_joint').pack(stamp, x1, x2, f),
                                  JointState)
        assert got == C.make_state(stamp, 'eha_joint', x1, x2, f)
        assert cdr.read_state_cdr(cdr.StateWriter('j').pack(stamp, x1, x2, f), 'j') == (
            stamp, x1, x2, f)
        got = deserialize_message(cdr.CommandWriter('eha_joint').pack(stamp, -0.01), JointState)
        assert got == C.make_command(stamp, 'eha_joint', -0.01)
        assert cdr.read_command_cdr(cdr.CommandWriter('j').pack(stamp, 0.02), 'j') == (stamp, 0.02)
        vals = [1.5, -2.0, 3.25, 4.0, 5e-9, -6.0]
        data = cdr.SignalsWriter(C.CONTROLLER_SIGNALS).pack(stamp, vals)
        assert deserialize_message(data, JointState) == C.make_signals(
            stamp, C.CONTROLLER_SIGNALS, vals)
        assert cdr.read_signals_cdr(data) == (stamp, tuple(vals))
        clock = deserialize_message(cdr.clock_cdr(stamp), Clock)
        assert C.time_to_ns(clock.clock) == stamp


def test_writers_keep_non_finite_values_for_the_readers_to_reject():
    data = cdr.StateWriter('j').pack(5, math.nan, 0.0, 0.0)
    with pytest.raises(C.ContractError, match='non-finite'):
        cdr.read_state_cdr(data, 'j')


def test_wrong_lengths_are_refused_with_the_field_named():
    with pytest.raises(C.ContractError, match='2 values for position, of length 1'):
        cdr.JointStateCdr(['j'], 1, 0, 0).pack(0, (1.0, 2.0))
    with pytest.raises(C.ContractError, match='6 signals expected, got 5'):
        cdr.SignalsWriter(C.CONTROLLER_SIGNALS).pack(0, [0.0] * 5)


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
