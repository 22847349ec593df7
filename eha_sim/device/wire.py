"""Wire format between the UDP driver (``eha_sim.device.udp_driver``) and an actuator (or the
emulator, ``eha_sim.device.emulator``), version 2: commands as horizons.  Little-endian
frames, one UDP datagram each, every one sealed with a CRC-32 (``zlib.crc32``) of the bytes
before it.

Sample indices are the **device's**: it numbers its samples from its own start (0, 1, ...,
one per sample period of its own clock).  The host adopts that numbering (the driver adds
a fixed offset, ``eha_sim.device.udp_driver``); the device never needs the host's clock.

Command frame, node -> device, ``44 + 8 n`` bytes (``command_size(n)``)::

    offset size  type   field
    0      4     char   magic  b'EHAC'
    4      2     u16    version (2)
    6      2     u16    flags: bit 0 ENABLE (0: the device goes to its safe state: 0 A,
                        every horizon held dropped; 1: it leaves it and applies horizons)
    8      4     u32    seq, +1 per frame
    12     8     i64    answered: the device sample index of the newest sample of the
                        message the horizon answers (-1: no horizon, a control frame)
    20     8     i64    first: the device sample index the first current is for
    28     8     i64    resend: send the sensor frames from this device sample on again
                        (-1: none); the device keeps the last ``RING`` of them
    36     2     u16    n: currents in the frame (0 .. ``MAX_CURRENTS``; 0 with answered -1)
    38     2     u16    reserved (0)
    40     8 n   f64[n] currents [A] for samples first .. first + n - 1, limited by the node
    40+8n  4     u32    CRC-32 of bytes 0 .. 39 + 8 n

``MAX_CURRENTS`` = 178 keeps a frame within one 1500-byte Ethernet MTU (1472 bytes of UDP
payload).  A horizon covers no sample more than ``command_timeout`` after its receipt, so
178 samples are more than the device can ever use at 1 kHz with the 10 ms timeout.

Sensor frame, device -> node, one per sample, 108 bytes (``SENSOR_SIZE``)::

    offset size  type   field
    0      4     char   magic  b'EHAS'
    4      2     u16    version (2)
    6      2     u16    flags: bit 0 ENABLED (the device applies horizons; 0: safe state),
                        bit 1 RESENT (a repeat, on request, of a frame sent before)
    8      4     u32    seq, +1 per frame sent the first time (a repeat keeps its seq; gaps
                        = lost frames)
    12     4     u32    boot: a random id drawn at the device's start (a new one: it
                        restarted, and its sample index started again from 0)
    16     8     i64    k: device sample index (0 at the device's start)
    24     8     f64    x1 position [m] at t_k
    32     8     f64    x2 velocity [m/s] (NaN: no velocity sensor -> the driver
                        differentiates x1)
    40     8     f64    x3 load pressure [Pa]
    48     8     f64    current the device applied over [t_k, t_k+1) [A], after its limits
    56     1     u8     source of that current (``eha_sim.horizon``: 0 fresh, 1 buffered,
                        2 uncovered, 3 idle, 4 safe)
    57     1     u8     limits that cut it (``LIMIT_BITS``: 1 saturated, 2 position limit,
                        4 velocity limit), 0 = none
    58     2     u16    reserved (0)
    60     4     u32    fault bits (``FAULT_BITS``), 0 = healthy
    64     40    5xf64  ground truth x1, x2, x3, mL, tau_L (emulator only; NaN on hardware)
    104    4     u32    CRC-32 of bytes 0 .. 103

A frame of the wrong size (for a command: not ``44 + 8 n`` for its own n), magic, version or
CRC is dropped and counted, never used; so is a command with a non-finite current or more
than ``MAX_CURRENTS``, and a sensor frame with an unknown source code.

The device's side of the protocol: it sends every sample's sensor frame to the address the
newest valid command frame came from; it applies, at each sample, the horizons it received
by that sample's time (``eha_sim.horizon.HorizonBuffer``, receipt times on its own clock:
the watchdog trips when none received within ``command_timeout`` covers the sample); each
command's ENABLE bit sets its state before its horizon is taken; a ``resend`` request is
answered at once from its ring of recent frames.
"""

from __future__ import annotations

import math
import socket
import struct
import zlib
from collections.abc import Sequence
from typing import NamedTuple

__all__ = ['COMMAND_HEAD', 'FAULT_BITS', 'FLAG_ENABLE', 'FLAG_ENABLED', 'FLAG_RESENT',
           'LIMIT_BITS', 'MAX_CURRENTS', 'RING', 'RX_ANCILLARY', 'SENSOR', 'SENSOR_SIZE',
           'SO_TIMESTAMPNS', 'VERSION', 'Command', 'FrameError', 'Sensor', 'command_size',
           'fault_names', 'kernel_rx_ns', 'limit_names', 'pack_command', 'pack_sensor',
           'unpack_command', 'unpack_sensor']

VERSION = 2
FLAG_ENABLE = 1  #: command: apply horizons (0: safe state)
FLAG_ENABLED = 1  #: sensor: the device applies horizons (0: safe state)
FLAG_RESENT = 2  #: sensor: a repeat on request
MAX_CURRENTS = 178
RING = 2048  #: sensor frames a device keeps for resend requests (2 s at 1 kHz)
COMMAND_HEAD = struct.Struct('<4sHHIqqqHH')
SENSOR = struct.Struct('<4sHHIIqddddBBHI5d')
_CRC = struct.Struct('<I')
SENSOR_SIZE = SENSOR.size + 4
_N_OFFSET = 36
FAULT_BITS = {1: 'sensor fault', 2: 'overpressure', 4: 'valve amplifier fault',
              8: 'overtemperature'}
LIMIT_BITS = {1: 'saturated', 2: 'position_limit', 4: 'velocity_limit'}
_SOURCES = 5  #: source codes 0 .. 4 (eha_sim.horizon)
_NAN5 = (math.nan,) * 5

#: Linux (asm-generic): a receipt time (CLOCK_REALTIME, ns) with every datagram; both ends
#: take the time a frame arrived from the kernel, not from when their process read it
SO_TIMESTAMPNS = getattr(socket, 'SO_TIMESTAMPNS', 35)
_TIMESPEC = struct.Struct('@qq')
#: ``recvmsg``'s ancillary buffer size for that time
RX_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)


def kernel_rx_ns(ancdata: list[tuple[int, int, bytes]], real_minus_mono: int) -> int | None:
    """A datagram's kernel receipt time on CLOCK_MONOTONIC [ns] (``real_minus_mono`` =
    ``time.time_ns() - time.monotonic_ns()`` now), None if ``recvmsg`` gave none."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec - real_minus_mono
    return None


class FrameError(ValueError):
    """Not a valid frame (size, magic, version, CRC or a field out of range)."""


class Command(NamedTuple):
    """A decoded command frame (sample indices are the device's)."""

    seq: int
    enable: bool
    answered: int  #: -1: no horizon (a control frame)
    first: int
    currents: tuple[float, ...]
    resend: int = -1  #: -1: no resend request


class Sensor(NamedTuple):
    """A decoded sensor frame (one sample)."""

    seq: int
    boot: int
    k: int
    x1: float
    x2: float
    x3: float
    applied: float
    source: int
    limits: int
    faults: int
    enabled: bool
    resent: bool
    truth: tuple[float, float, float, float, float] | None


def command_size(n: int) -> int:
    """Bytes of a command frame with ``n`` currents."""
    return COMMAND_HEAD.size + 8 * n + 4


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _open(data: bytes, size: int, magic: bytes, what: str) -> None:
    if len(data) != size:
        msg = f'{what} frame of {len(data)} bytes, expected {size}'
        raise FrameError(msg)
    if _CRC.unpack_from(data, size - 4)[0] != zlib.crc32(memoryview(data)[:size - 4]):
        msg = f'{what} frame: CRC mismatch'
        raise FrameError(msg)
    if data[:4] != magic:
        msg = f'{what} frame: magic {bytes(data[:4])!r}, expected {magic!r}'
        raise FrameError(msg)
    version = struct.unpack_from('<H', data, 4)[0]
    if version != VERSION:
        msg = f'{what} frame: version {version}, expected {VERSION}'
        raise FrameError(msg)


def pack_command(seq: int, answered: int = -1, first: int = 0,
                 currents: Sequence[float] = (), enable: bool = True,
                 resend: int = -1) -> bytes:
    """A command frame (``answered = -1`` and no currents: a control frame)."""
    n = len(currents)
    if n > MAX_CURRENTS:
        msg = f'{n} currents in one command frame; at most {MAX_CURRENTS}'
        raise ValueError(msg)
    head = COMMAND_HEAD.pack(b'EHAC', VERSION, FLAG_ENABLE if enable else 0, seq & 0xFFFFFFFF,
                             answered, first, resend, n, 0)
    return _seal(head + struct.pack(f'<{n}d', *currents))


def unpack_command(data: bytes) -> Command:
    """Decode a command frame or raise ``FrameError`` naming what is wrong."""
    if len(data) < command_size(0):
        msg = f'command frame of {len(data)} bytes, at least {command_size(0)} expected'
        raise FrameError(msg)
    n = struct.unpack_from('<H', data, _N_OFFSET)[0]
    if n > MAX_CURRENTS:
        msg = f'command frame says {n} currents; at most {MAX_CURRENTS}'
        raise FrameError(msg)
    _open(data, command_size(n), b'EHAC', 'command')
    _m, _v, flags, seq, answered, first, resend, _n, _r = COMMAND_HEAD.unpack_from(data)
    currents = struct.unpack_from(f'<{n}d', data, COMMAND_HEAD.size)
    if not all(math.isfinite(u) for u in currents):
        msg = f'command frame with a non-finite current in {currents!r}'
        raise FrameError(msg)
    if n and (answered < 0 or first <= answered):
        msg = (f'command frame: a horizon must start after the sample it answers '
               f'(answered {answered}, first {first})')
        raise FrameError(msg)
    return Command(seq, bool(flags & FLAG_ENABLE), answered, first, currents, resend)


def pack_sensor(seq: int, boot: int, k: int, x: Sequence[float], applied: float,
                source: int, faults: int = 0,
                truth: Sequence[float] | None = None, *, enabled: bool = True,
                limits: int = 0, resent: bool = False) -> bytes:
    """A sensor frame for sample ``k``; ``truth`` None on hardware."""
    flags = (FLAG_ENABLED if enabled else 0) | (FLAG_RESENT if resent else 0)
    tr = truth if truth is not None else _NAN5
    return _seal(SENSOR.pack(b'EHAS', VERSION, flags, seq & 0xFFFFFFFF, boot & 0xFFFFFFFF, k,
                             x[0], x[1], x[2], applied, source, limits, 0, faults, *tr))


def unpack_sensor(data: bytes) -> Sensor:
    """Decode a sensor frame or raise ``FrameError`` naming what is wrong."""
    _open(data, SENSOR_SIZE, b'EHAS', 'sensor')
    (_m, _v, flags, seq, boot, k, x1, x2, x3, applied, source, limits, _r, faults,
     t1, t2, t3, t4, t5) = SENSOR.unpack_from(data)
    if source >= _SOURCES:
        msg = f'sensor frame with source code {source}; known: 0 .. {_SOURCES - 1}'
        raise FrameError(msg)
    # ground truth is all or nothing: NaN in any of its fields means the device has none
    truth = None if math.isnan(t1 + t2 + t3 + t4 + t5) else (t1, t2, t3, t4, t5)
    return Sensor(seq, boot, k, x1, x2, x3, applied, source, limits, faults,
                  bool(flags & FLAG_ENABLED), bool(flags & FLAG_RESENT), truth)


def _names(bits: int, table: dict[int, str], what: str) -> tuple[str, ...]:
    names = [n for b, n in table.items() if bits & b]
    rest = bits & ~sum(table)
    if rest:
        names.append(f'unknown {what} bits {rest:#x}')
    return tuple(names)


def fault_names(bits: int) -> tuple[str, ...]:
    """The device faults a sensor frame's fault bits report."""
    return _names(bits, FAULT_BITS, 'fault')


def limit_names(bits: int) -> tuple[str, ...]:
    """The limits a sensor frame's limit bits report (``SafetyLayer.flags`` names)."""
    return _names(bits, LIMIT_BITS, 'limit')
