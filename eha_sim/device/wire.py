"""Wire format between the UDP driver (``eha_sim.device.udp_driver``) and an actuator (or the
emulator, ``eha_sim.device.emulator``): fixed-size little-endian frames, one UDP datagram each.

Command frame, node -> device, 32 bytes (``COMMAND``)::

    offset size type   field
    0      4    char   magic  b'EHAC'
    4      2    u16    version (1)
    6      2    u16    flags: bit 0 ENABLE (0: the device must apply 0 A)
    8      4    u32    seq, +1 per frame
    12     8    i64    stamp_ns of the joint_states sample the current answers (information)
    20     8    f64    current [A], already limited by the node
    28     4    u32    CRC-32 (zlib.crc32) of bytes 0..27

Sensor frame, device -> node, 100 bytes (``SENSOR``)::

    0      4    char   magic  b'EHAS'
    4      2    u16    version (1)
    6      2    u16    flags (0)
    8      4    u32    seq, +1 per frame (gaps = lost frames)
    12     8    u64    device sample counter
    20     8    f64    x1 position [m]
    28     8    f64    x2 velocity [m/s] (NaN: no velocity sensor -> the driver differentiates)
    36     8    f64    x3 load pressure [Pa]
    44     8    f64    current the device applies [A]
    52     4    u32    fault bits (``FAULT_BITS``), 0 = healthy
    56     40   5xf64  ground truth x1, x2, x3, mL, tau_L (emulator only; NaN on hardware)
    96     4    u32    CRC-32 of bytes 0..95

A frame of the wrong size, magic, version or CRC is dropped and counted, never used.  The
device sends one sensor frame per sample to the address the latest command came from; it
applies the newest command and goes to 0 A by itself after ``DEVICE_TIMEOUT_S`` without one.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

__all__ = ['COMMAND', 'DEVICE_TIMEOUT_S', 'FAULT_BITS', 'FLAG_ENABLE', 'SENSOR', 'Command',
           'FrameError', 'Sensor', 'fault_names', 'pack_command', 'pack_sensor',
           'unpack_command', 'unpack_sensor']

VERSION = 1
FLAG_ENABLE = 1
DEVICE_TIMEOUT_S = 0.05
COMMAND = struct.Struct('<4sHHIqd')
SENSOR = struct.Struct('<4sHHIQddddI5d')
_CRC = struct.Struct('<I')
COMMAND_SIZE = COMMAND.size + 4
SENSOR_SIZE = SENSOR.size + 4
FAULT_BITS = {1: 'sensor fault', 2: 'overpressure', 4: 'valve amplifier fault',
              8: 'overtemperature'}


class FrameError(ValueError):
    """Not a valid frame (size, magic, version or CRC)."""


@dataclass(frozen=True)
class Command:
    seq: int
    stamp_ns: int
    current: float
    enable: bool


@dataclass(frozen=True)
class Sensor:
    seq: int
    k: int
    x1: float
    x2: float
    x3: float
    applied: float
    faults: int
    truth: tuple[float, float, float, float, float] | None


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _open(data: bytes, size: int, magic: bytes) -> bytes:
    if len(data) != size:
        msg = f'frame of {len(data)} bytes, expected {size}'
        raise FrameError(msg)
    body = data[:-4]
    if _CRC.unpack_from(data, size - 4)[0] != zlib.crc32(body):
        msg = 'CRC mismatch'
        raise FrameError(msg)
    if body[:4] != magic:
        msg = f'magic {body[:4]!r}, expected {magic!r}'
        raise FrameError(msg)
    return body


def pack_command(seq: int, stamp_ns: int, current: float, enable: bool = True) -> bytes:
    return _seal(COMMAND.pack(b'EHAC', VERSION, FLAG_ENABLE if enable else 0,
                              seq & 0xFFFFFFFF, stamp_ns, current))


def unpack_command(data: bytes) -> Command:
    body = _open(data, COMMAND_SIZE, b'EHAC')
    _m, ver, flags, seq, stamp, cur = COMMAND.unpack(body)
    if ver != VERSION:
        msg = f'version {ver}, expected {VERSION}'
        raise FrameError(msg)
    if not math.isfinite(cur):
        msg = f'non-finite current {cur!r}'
        raise FrameError(msg)
    return Command(seq, stamp, cur, bool(flags & FLAG_ENABLE))


def pack_sensor(seq: int, k: int, x: tuple[float, float, float], applied: float,
                faults: int = 0,
                truth: tuple[float, float, float, float, float] | None = None) -> bytes:
    tr = truth if truth is not None else (math.nan,) * 5
    return _seal(SENSOR.pack(b'EHAS', VERSION, 0, seq & 0xFFFFFFFF, k, x[0], x[1], x[2],
                             applied, faults, *tr))


def unpack_sensor(data: bytes) -> Sensor:
    body = _open(data, SENSOR_SIZE, b'EHAS')
    _m, ver, _flags, seq, k, x1, x2, x3, applied, faults, *tr = SENSOR.unpack(body)
    if ver != VERSION:
        msg = f'version {ver}, expected {VERSION}'
        raise FrameError(msg)
    truth = tuple(tr) if all(math.isfinite(v) for v in tr) else None
    return Sensor(seq, k, x1, x2, x3, applied, faults, truth)  # type: ignore[arg-type]


def fault_names(bits: int) -> tuple[str, ...]:
    names = [n for b, n in FAULT_BITS.items() if bits & b]
    rest = bits & ~sum(FAULT_BITS)
    if rest:
        names.append(f'unknown fault bits {rest:#x}')
    return tuple(names)
