"""The contract's messages as bytes: little-endian CDR readers and precompiled writers.

On the 1 kHz paths the nodes take and give serialized messages (``raw=True`` subscriptions,
``Publisher.publish(bytes)``): reading and writing CDR here costs a few microseconds where
building the Python message costs tens.  XCDR1, little-endian, as rmw_fastrtps writes it;
``test/test_contract_cdr.py`` checks every reader and writer against rmw's own serialiser.
Pure Python (``struct``): no ROS import.
"""

from __future__ import annotations

import struct as _struct
from collections.abc import Sequence
from typing import Any

from eha_msgs_py.errors import ContractError, joint_index, require_finite

__all__ = ['CommandWriter', 'JointStateCdr', 'SignalsWriter', 'StateWriter', 'clock_cdr',
           'read_command_cdr', 'read_reference_cdr', 'read_signals_cdr', 'read_state_cdr']

JOINT_STATES_NAME = 'joint_states'
VALVE_COMMAND_NAME = 'valve_command'
REFERENCE_NAME = 'reference'


class _Cdr:
    """Minimal little-endian CDR reader (XCDR1, as rmw_fastrtps serialises ROS 2 messages)."""

    __slots__ = ('body', 'off')

    def __init__(self, data: bytes) -> None:
        if bytes(data[0:2]) != b'\x00\x01':
            msg = f'not little-endian CDR (encapsulation {bytes(data[0:2])!r})'
            raise ContractError(msg)
        self.body = memoryview(data)[4:]
        self.off = 0

    def u32(self) -> int:
        self.off += -self.off % 4
        (v,) = _U32.unpack_from(self.body, self.off)
        self.off += 4
        return v

    def time_ns(self) -> int:
        self.off += -self.off % 4
        sec, nsec = _TIME.unpack_from(self.body, self.off)
        self.off += 8
        return sec * 1_000_000_000 + nsec

    def string(self) -> str:
        n = self.u32()
        s = bytes(self.body[self.off:self.off + n - 1]).decode()
        self.off += n
        return s

    def strings(self) -> list[str]:
        return [self.string() for _ in range(self.u32())]

    def skip_string(self) -> None:
        n = self.u32()
        self.off += n

    def doubles(self) -> tuple[float, ...]:
        n = self.u32()
        if not n:
            return ()
        self.off += -self.off % 8
        v = _struct.unpack_from(f'<{n}d', self.body, self.off)
        self.off += 8 * n
        return v


_U32 = _struct.Struct('<I')


_TIME = _struct.Struct('<iI')


_D1 = _struct.Struct('<d')


def _cdr(what: str, fn: Any, data: bytes) -> Any:
    try:
        return fn(_Cdr(data))
    except (_struct.error, UnicodeDecodeError, IndexError) as exc:
        msg = f'{what}: malformed CDR: {exc}'
        raise ContractError(msg) from None


def _joint_state_cdr(r: _Cdr) -> tuple[int, list[str], tuple, tuple, tuple]:
    stamp = r.time_ns()
    r.skip_string()  # frame_id
    names = r.strings()
    return stamp, names, r.doubles(), r.doubles(), r.doubles()


def read_signals_cdr(data: bytes) -> tuple[int, tuple[float, ...]]:
    """(stamp_ns, position values) straight from a serialized ``JointState`` (a subscription
    with ``raw=True``): about half the receive cost of building the Python message, for
    monitors of the observation topics.  Little-endian CDR as rmw_fastrtps writes it;
    ``ContractError`` for anything else or a truncated buffer."""
    stamp, _, pos, _, _ = _cdr('JointState', _joint_state_cdr, data)
    return (stamp, pos)


def read_state_cdr(data: bytes, joint: str) -> tuple[int, float, float, float]:
    """``read_state`` from the serialized message (``raw=True`` subscription)."""
    stamp, names, pos, vel, eff = _cdr(JOINT_STATES_NAME, _joint_state_cdr, data)
    i = joint_index(names, joint, JOINT_STATES_NAME)
    n = len(names)
    if len(pos) != n or len(vel) != n or len(eff) != n:
        e = (f'{JOINT_STATES_NAME}: {n} names but {len(pos)} positions, '
             f'{len(vel)} velocities, {len(eff)} efforts')
        raise ContractError(e)
    vals = (pos[i], vel[i], eff[i])
    require_finite(vals, JOINT_STATES_NAME)
    return (stamp, *vals)


def read_command_cdr(data: bytes, joint: str,
                     what: str = VALVE_COMMAND_NAME) -> tuple[int, float]:
    """``read_command`` from the serialized message (``raw=True`` subscription)."""
    stamp, names, _, _, eff = _cdr(what, _joint_state_cdr, data)
    i = joint_index(names, joint, what)
    if len(eff) != len(names):
        e = f'{what}: {len(names)} names but {len(eff)} efforts'
        raise ContractError(e)
    require_finite((eff[i],), what)
    return (stamp, eff[i])


def _trajectory_cdr(r: _Cdr) -> tuple[int, list[str], list[tuple]]:
    stamp = r.time_ns()
    r.skip_string()
    names = r.strings()
    points = []
    body, u32, unpack, d1 = r.body, _U32.unpack_from, _struct.unpack_from, _D1.unpack_from
    n_points = r.u32()
    off = r.off
    for _ in range(n_points):  # the hot loop, inlined: 4 sequences of doubles + a Duration
        seqs = []
        for _k in range(4):
            off += -off % 4
            (n,) = u32(body, off)
            off += 4
            if n == 1:
                off += -off % 8
                seqs.append(d1(body, off))
                off += 8
            elif n:
                off += -off % 8
                seqs.append(unpack(f'<{n}d', body, off))
                off += 8 * n
            else:
                seqs.append(())
        off += -off % 4
        sec, nsec = _TIME.unpack_from(body, off)
        off += 8
        points.append((sec * 1_000_000_000 + nsec, *seqs))
    r.off = off
    return stamp, names, points


def read_reference_cdr(data: bytes,
                       joint: str) -> list[tuple[int, tuple[float, float, float, float]]]:
    """``read_reference`` from the serialized message (``raw=True`` subscription): a
    20-point preview costs ~40 us this way against ~150 us to build the Python message and
    read it."""
    base, names, points = _cdr(REFERENCE_NAME, _trajectory_cdr, data)
    j = joint_index(names, joint, REFERENCE_NAME)
    n = len(names)
    out = []
    for off, p, v, a, e in points:
        if not (len(p) == len(v) == len(a) == len(e) == n):
            msg = f'{REFERENCE_NAME}: a point does not carry {n} position/velocity/accel/jerk'
            raise ContractError(msg)
        vals = (p[j], v[j], a[j], e[j])
        require_finite(vals, REFERENCE_NAME)
        out.append((base + off, vals))
    return out


class JointStateCdr:
    """A ``JointState`` serialized straight to bytes for ``Publisher.publish(bytes)``.

    The names, ``frame_id`` and the lengths of ``position``, ``velocity`` and ``effort`` are
    fixed at construction; ``pack(stamp_ns, position, velocity, effort)`` writes the stamp
    and the values with one precompiled ``struct`` and returns little-endian XCDR1 bytes, as
    rmw_fastrtps writes them: ``rclpy.serialization.deserialize_message`` gives back the
    same message (test_contract_cdr; rmw's own bytes differ only in padding, which it leaves
    uninitialised, and in 8 unused trailing bytes).  On the 1 kHz paths this replaces
    filling a Python message and converting it at publish (~13 us) with ~5 us.
    """

    __slots__ = ('names', 'lengths', '_struct', '_consts', 'size')

    def __init__(self, names: Sequence[str], n_position: int, n_velocity: int,
                 n_effort: int, frame_id: str = '') -> None:
        self.names = tuple(names)
        self.lengths = (n_position, n_velocity, n_effort)
        fmt = ['<4siI']
        consts: list[bytes] = []
        chunk = bytearray()
        off = 8  #: body offset (after the 4-byte encapsulation): the stamp is done

        def u32(v: int) -> None:
            nonlocal off
            pad = -off % 4
            chunk.extend(bytes(pad) + _U32.pack(v))
            off += pad + 4

        def string(text: str) -> None:
            nonlocal off
            raw = text.encode() + b'\x00'
            u32(len(raw))
            chunk.extend(raw)
            off += len(raw)

        string(frame_id)
        u32(len(self.names))
        for n in self.names:
            string(n)
        for n in self.lengths:
            u32(n)
            if n:
                pad = -off % 8
                chunk.extend(bytes(pad))
                off += pad
                consts.append(bytes(chunk))
                fmt.append(f'{len(chunk)}s{n}d')
                chunk.clear()
                off += 8 * n
        if chunk:
            consts.append(bytes(chunk))
            fmt.append(f'{len(chunk)}s')
        self._struct = _struct.Struct(''.join(fmt))
        self._consts = tuple(consts)
        self.size = self._struct.size

    def pack(self, stamp_ns: int, position: Sequence[float] = (),
             velocity: Sequence[float] = (), effort: Sequence[float] = ()) -> bytes:
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        args: list[Any] = [_ENCAPSULATION, sec, nsec]
        consts = iter(self._consts)
        for field, values, n in zip(('position', 'velocity', 'effort'),
                                    (position, velocity, effort), self.lengths):
            if len(values) != n:
                msg = f'JointStateCdr: {len(values)} values for {field}, of length {n}'
                raise ContractError(msg)
            if n:
                args.append(next(consts))
                args.extend(values)
        args.extend(consts)
        return self._struct.pack(*args)


class StateWriter:
    """``joint_states`` as bytes: ``pack(stamp_ns, x1, x2, force)`` (``make_state``'s message)."""

    __slots__ = ('_pack', '_c')

    def __init__(self, joint: str) -> None:
        w = JointStateCdr([joint], 1, 1, 1)
        self._pack = w._struct.pack  # noqa: SLF001 - one call, no per-field checks
        self._c = w._consts  # noqa: SLF001

    def pack(self, stamp_ns: int, x1: float, x2: float, force: float) -> bytes:
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        c = self._c
        return self._pack(_ENCAPSULATION, sec, nsec, c[0], x1, c[1], x2, c[2], force)


class CommandWriter:
    """``valve_command`` / ``applied_current`` as bytes: ``pack(stamp_ns, current)``."""

    __slots__ = ('_pack', '_c')

    def __init__(self, joint: str) -> None:
        w = JointStateCdr([joint], 0, 0, 1)
        self._pack = w._struct.pack  # noqa: SLF001
        self._c = w._consts  # noqa: SLF001

    def pack(self, stamp_ns: int, current: float) -> bytes:
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return self._pack(_ENCAPSULATION, sec, nsec, self._c[0], current)


class SignalsWriter:
    """``controller_state`` / ``sim/ground_truth`` as bytes: ``pack(stamp_ns, values)``
    (``make_signals``'s message: the names, the values in ``position``)."""

    __slots__ = ('_pack', '_c', 'n')

    def __init__(self, names: tuple[tuple[str, str], ...]) -> None:
        self.n = len(names)
        w = JointStateCdr([n for n, _ in names], self.n, 0, 0)
        self._pack = w._struct.pack  # noqa: SLF001
        self._c = w._consts  # noqa: SLF001

    def pack(self, stamp_ns: int, values: Sequence[float]) -> bytes:
        if len(values) != self.n:
            msg = f'{self.n} signals expected, got {len(values)}'
            raise ContractError(msg)
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        c = self._c
        return self._pack(_ENCAPSULATION, sec, nsec, c[0], *values, c[1])


_ENCAPSULATION = b'\x00\x01\x00\x00'  #: CDR little-endian, no options


_CLOCK_CDR = _struct.Struct('<4siI')


def clock_cdr(stamp_ns: int) -> bytes:
    """``rosgraph_msgs/Clock`` at ``stamp_ns`` as bytes (``/clock``, lockstep)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return _CLOCK_CDR.pack(_ENCAPSULATION, sec, nsec)
