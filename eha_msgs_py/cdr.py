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

__all__ = ['HorizonWriter', 'JointStateCdr', 'SeriesWriter', 'SignalSeriesWriter',
           'StateSeriesWriter', 'StateWriter', 'TrajectoryCdr', 'clock_cdr', 'header_stamp_cdr',
           'read_diagnostics_cdr', 'read_horizon_cdr', 'read_reference_cdr',
           'read_signal_series_cdr', 'read_state_series_cdr',
           'read_trajectory_cdr', 'trajectory_span']

STATE_SERIES_NAME = 'joint_state_series'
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


def _trajectory_cdr(r: _Cdr) -> tuple[int, str, list[str], list[tuple]]:
    stamp = r.time_ns()
    frame_id = r.string()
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
    return stamp, frame_id, names, points


def read_reference_cdr(data: bytes,
                       joint: str) -> list[tuple[int, tuple[float, float, float, float]]]:
    """``read_reference`` from the serialized message (``raw=True`` subscription): a
    20-point preview costs ~40 us this way against ~150 us to build the Python message and
    read it."""
    base, _frame, names, points = _cdr(REFERENCE_NAME, _trajectory_cdr, data)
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


_ENCAPSULATION = b'\x00\x01\x00\x00'  #: CDR little-endian, no options


_CLOCK_CDR = _struct.Struct('<4siI')


def clock_cdr(stamp_ns: int) -> bytes:
    """``rosgraph_msgs/Clock`` at ``stamp_ns`` as bytes (``/clock``, lockstep)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return _CLOCK_CDR.pack(_ENCAPSULATION, sec, nsec)


# ------------------------------------------------------------------------- trajectories
class TrajectoryCdr:
    """A ``trajectory_msgs/JointTrajectory`` of a fixed shape serialized straight to bytes.

    The joint names, ``frame_id``, the number of points and the lengths of each point's
    ``positions``, ``velocities``, ``accelerations`` and ``effort`` are fixed at
    construction; ``pack(stamp_ns, values, offsets_ns)`` writes the stamp, every point's
    values (flat, point by point, field by field) and its ``time_from_start`` with one
    precompiled ``struct``: little-endian XCDR1 as rmw_fastrtps writes it
    (``test/test_contract_cdr.py`` reads it back with rmw's deserialiser).
    """

    __slots__ = ('names', 'widths', 'n_points', 'frame_id', '_pack', '_consts', '_per_point')

    def __init__(self, names: Sequence[str], widths: tuple[int, int, int, int], n_points: int,
                 frame_id: str = '') -> None:
        self.names, self.widths = tuple(names), widths
        self.n_points, self.frame_id = n_points, frame_id
        self._per_point = sum(widths)
        fmt = ['<4siI']
        consts: list[bytes] = []
        chunk = bytearray()
        off = 8  #: body offset (after the 4-byte encapsulation): the stamp is done

        def align(n: int) -> None:
            nonlocal off
            pad = -off % n
            chunk.extend(bytes(pad))
            off += pad

        def u32(v: int) -> None:
            nonlocal off
            align(4)
            chunk.extend(_U32.pack(v))
            off += 4

        def string(text: str) -> None:
            nonlocal off
            raw = text.encode() + b'\x00'
            u32(len(raw))
            chunk.extend(raw)
            off += len(raw)

        def flush(field: str) -> None:
            consts.append(bytes(chunk))
            fmt.append(f'{len(chunk)}s{field}')
            chunk.clear()

        string(frame_id)
        u32(len(self.names))
        for name in self.names:
            string(name)
        u32(n_points)
        for _ in range(n_points):
            for n in widths:
                u32(n)
                if n:
                    align(8)
                    flush(f'{n}d')
                    off += 8 * n
            align(4)
            flush('iI')  # time_from_start
            off += 8
        if chunk:
            consts.append(bytes(chunk))
            fmt.append(f'{len(chunk)}s')
        self._pack = _struct.Struct(''.join(fmt)).pack
        self._consts = tuple(consts)

    def pack(self, stamp_ns: int, values: Sequence[float], offsets_ns: Sequence[int]) -> bytes:
        """The message with ``values`` (``n_points`` x the point's width, flat) at
        ``stamp_ns`` + ``offsets_ns[i]``."""
        if len(values) != self.n_points * self._per_point or len(offsets_ns) != self.n_points:
            msg = (f'TrajectoryCdr: {len(values)} values and {len(offsets_ns)} offsets for '
                   f'{self.n_points} points of {self._per_point}')
            raise ContractError(msg)
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        args: list[Any] = [_ENCAPSULATION, sec, nsec]
        consts = iter(self._consts)
        widths = self.widths
        i = 0
        for off in offsets_ns:
            for n in widths:
                if n:
                    args.append(next(consts))
                    args.extend(values[i:i + n])
                    i += n
            args.append(next(consts))
            args.extend(divmod(off, 1_000_000_000))
        args.extend(consts)
        return self._pack(*args)


class SeriesWriter:
    """``TrajectoryCdr`` of every length up to a maximum, built on first use (the last
    message of a run may hold fewer samples)."""

    __slots__ = ('names', 'widths', 'frame_id', '_by_n')

    def __init__(self, names: Sequence[str], widths: tuple[int, int, int, int],
                 frame_id: str = '') -> None:
        self.names, self.widths, self.frame_id = tuple(names), widths, frame_id
        self._by_n: dict[int, TrajectoryCdr] = {}

    def pack(self, stamp_ns: int, values: Sequence[float], offsets_ns: Sequence[int]) -> bytes:
        """See ``TrajectoryCdr.pack``."""
        n = len(offsets_ns)
        w = self._by_n.get(n)
        if w is None:
            w = self._by_n[n] = TrajectoryCdr(self.names, self.widths, n, self.frame_id)
        return w.pack(stamp_ns, values, offsets_ns)


class StateSeriesWriter(SeriesWriter):
    """``joint_state_series``: per sample positions [x1], velocities [x2], effort [A x3]."""

    def __init__(self, joint: str) -> None:
        super().__init__([joint], (1, 1, 0, 1))


class HorizonWriter(SeriesWriter):
    """``valve_command``: per planned sample effort [u]; ``frame_id`` = the session id."""

    def __init__(self, joint: str, session: str = '') -> None:
        super().__init__([joint], (0, 0, 0, 1), session)


class SignalSeriesWriter(SeriesWriter):
    """``controller_state``, ``sim/ground_truth``, ``applied_current``: joint_names are the
    signal names, each point's ``positions`` the values at its time."""

    def __init__(self, names: Sequence[tuple[str, str]]) -> None:
        super().__init__([n for n, _ in names], (len(names), 0, 0, 0))


def read_trajectory_cdr(data: bytes, what: str = 'JointTrajectory'
                        ) -> tuple[int, str, list[str], list[tuple]]:
    """(stamp_ns, frame_id, joint_names, points) of a serialized ``JointTrajectory``;
    points[i] = (time_from_start_ns, positions, velocities, accelerations, effort)."""
    return _cdr(what, _trajectory_cdr, data)


def read_state_series_cdr(data: bytes, joint: str) -> list[tuple[int, float, float, float]]:
    """``joint_state_series``: [(sample stamp_ns, x1 m, x2 m/s, force N)] of ``joint``, or
    ``ContractError`` (wrong joint, a point without one value per field, non-finite)."""
    base, _frame, names, points = _cdr(STATE_SERIES_NAME, _trajectory_cdr, data)
    j = joint_index(names, joint, STATE_SERIES_NAME)
    n = len(names)
    out = []
    for off, pos, vel, _acc, eff in points:
        if not (len(pos) == len(vel) == len(eff) == n):
            msg = f'{STATE_SERIES_NAME}: a point does not carry {n} positions/velocities/efforts'
            raise ContractError(msg)
        vals = (pos[j], vel[j], eff[j])
        require_finite(vals, STATE_SERIES_NAME)
        out.append((base + off, *vals))
    if not out:
        msg = f'{STATE_SERIES_NAME}: no points'
        raise ContractError(msg)
    return out


def read_horizon_cdr(data: bytes, joint: str) -> tuple[int, str, list[tuple[int, float]]]:
    """``valve_command``: (stamp_ns of the sample it answers, session id, [(sample stamp_ns,
    current A)]) of ``joint``, or ``ContractError``."""
    base, frame, names, points = _cdr(VALVE_COMMAND_NAME, _trajectory_cdr, data)
    j = joint_index(names, joint, VALVE_COMMAND_NAME)
    n = len(names)
    out = []
    for off, _pos, _vel, _acc, eff in points:
        if len(eff) != n:
            msg = f'{VALVE_COMMAND_NAME}: a point does not carry {n} efforts'
            raise ContractError(msg)
        require_finite((eff[j],), VALVE_COMMAND_NAME)
        out.append((base + off, eff[j]))
    if not out:
        msg = f'{VALVE_COMMAND_NAME}: no points'
        raise ContractError(msg)
    return base, frame, out


def read_signal_series_cdr(data: bytes, what: str = 'signal series'
                           ) -> tuple[list[str], list[tuple[int, tuple[float, ...]]]]:
    """A signal series (``controller_state``, ``sim/ground_truth``, ``applied_current``):
    (signal names, [(sample stamp_ns, values)])."""
    base, _frame, names, points = _cdr(what, _trajectory_cdr, data)
    return names, [(base + off, pos) for off, pos, _v, _a, _e in points]


def header_stamp_cdr(data: bytes, what: str = 'message') -> int:
    """``header.stamp`` [ns] of a serialized message that begins with a ``std_msgs/Header``
    (``JointState``, ``JointTrajectory``), without reading the rest."""
    return _cdr(what, _Cdr.time_ns, data)


def trajectory_span(data: bytes) -> tuple[int, int]:
    """(header stamp_ns, number of points) of a serialized ``JointTrajectory``, without
    reading the points: what a recorder needs to count the samples it keeps."""
    def span(r: _Cdr) -> tuple[int, int]:
        stamp = r.time_ns()
        r.skip_string()  # frame_id
        for _ in range(r.u32()):
            r.skip_string()
        return stamp, r.u32()

    return _cdr('JointTrajectory', span, data)


def read_diagnostics_cdr(data: bytes) -> tuple[int, list[tuple[int, str, str, str,
                                                                dict[str, str]]]]:
    """A serialized ``diagnostic_msgs/DiagnosticArray``: (header stamp_ns, [(level, name,
    message, hardware_id, {key: value})]) (``/diagnostics``, read back from a bag)."""
    def read(r: _Cdr) -> tuple[int, list[tuple[int, str, str, str, dict[str, str]]]]:
        stamp = r.time_ns()
        r.skip_string()  # frame_id
        out = []
        for _ in range(r.u32()):
            level = r.body[r.off]
            r.off += 1
            name, message, hw = r.string(), r.string(), r.string()
            values = {}
            for _k in range(r.u32()):
                key = r.string()
                values[key] = r.string()
            out.append((level, name, message, hw, values))
        return stamp, out

    return _cdr('diagnostic_msgs/DiagnosticArray', read, data)
