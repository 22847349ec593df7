"""``UdpDriver``: an actuator on UDP (wire format ``eha_sim.device.wire``, version 2) behind
the driver contract (``eha_sim.driver``).

**Sample indices and clocks.**  The device runs the sample clock: it numbers its samples from
its own start and sends one sensor frame per sample.  The host adopts that numbering with a
fixed offset: host sample n is device sample ``k0 + n``, where ``start()`` picks ``k0``, a
multiple of ``samples_per_message`` (M) a sample or two ahead of the newest frame, so that
both numberings put the message boundaries (jM + M - 1) on the same samples, which the
device's fresh/buffered count relies on.  ``send`` adds ``k0`` to a horizon's indices,
``read`` subtracts it.

The host's time of sample n is ``epoch_mono_ns + n dt`` (CLOCK_MONOTONIC): the earliest
arrival of that sample's frame, tracked as the minimum over the last 0.1-0.2 s of every
frame's kernel receipt time (SO_TIMESTAMPNS) less its index times dt, so it follows a device
clock that runs fast or slow against the host's, and a host process that stalls does not
move it.  The plant node wakes at those times (``eha_sim.ros.driver_node``) and stamps
sample n ``epoch_ns + n dt`` in ROS time, with ``epoch_ns`` taken at ``start()``: the
stamps are the device's sample times as the host saw them, late by the device's send
latency and the transit (about 0.1 ms on loopback), and they drift with the device's clock
against the host's (50 ppm: 0.18 s an hour).

``read(until)`` drains the socket (the node wakes once per message, so M or more frames are
queued), waits up to ``frame_wait_s`` for a frame up to ``until`` that has not arrived yet,
and returns every sample from the last one returned to ``until``, in order, as ``Reading``
(host index, x, applied current, source, truth where the device gives it, faults).  Frames
after ``until`` wait for the next call.  A missing frame with later ones behind it was lost:
the driver asks the device to send it again (``resend``); one still missing after
``sensor_timeout_s`` is given up (``skipped_samples``) and the samples after it are returned.

Faults, all ``DriverError`` (the plant node turns them into its safe state):

* no valid sensor frame for ``sensor_timeout_s`` (device dead, cable pulled, stalled);
* the socket reports an error (e.g. ICMP port unreachable: nothing listens at the port);
* the device's own fault bits (reported in ``Reading.faults``; the node raises).

Invalid frames (size, magic, version, CRC) are dropped and counted (``bad_frames``); gaps in
the device's sequence numbers are counted as ``lost_frames``.  ``safe()`` sends ENABLE = 0
(0 A, latched in the device) and repeats it every 20 ms until ``enable()``, so a device that
restarts learns where to send and in what state to be; the driver then re-aligns to the new
device numbering (a new ``boot`` id), the samples of the outage left out (the host's sample
index keeps counting with the host's clock).

Pure Python (sockets), no rclpy.
"""

from __future__ import annotations

import math
import select
import socket
import time
from typing import Any

from eha_sim.device import wire
from eha_sim.driver import Differentiator, DriverError, Reading
from eha_sim.horizon import Horizon

__all__ = ['UdpDriver']

_WINDOW_NS = 100_000_000  #: the epoch's minimum is taken over the last 1-2 such windows
_STATE_REPEAT_NS = 20_000_000  #: the safe state is repeated this often
_RESEND_AFTER_NS = 1_000_000  #: a resend request is repeated no sooner than this
_INF = float('inf')


class UdpDriver:
    """One actuator on UDP (see the module doc)."""

    supports_lockstep = False

    def __init__(self, host: str = '127.0.0.1', port: int = 47800, *, rate_hz: float = 1000.0,
                 batch: int = 1, sensor_timeout_s: float = 0.02, connect_timeout_s: float = 0.5,
                 frame_wait_s: float | None = None, safety: Any = None) -> None:
        if batch < 1:
            msg = f'UdpDriver needs batch >= 1 samples per message, got {batch}'
            raise ValueError(msg)
        self.addr = (host, port)
        self.dt_ns = round(1e9 / rate_hz)
        self.batch = batch
        self.sensor_timeout_ns = round(sensor_timeout_s * 1e9)
        self.connect_timeout_s = connect_timeout_s
        wait = min(0.002, batch / rate_hz / 2) if frame_wait_s is None else frame_wait_s
        self.frame_wait_ns = round(wait * 1e9)
        #: a ``SafetyLayer`` whose counters mirror the device's limit interventions (the
        #: node's diagnostics), or None
        self.safety = safety
        self.sock: socket.socket | None = None
        self.seq = 0
        self.enabled = True  #: the ENABLE bit of every frame sent
        self.boot: int | None = None
        self.k0: int | None = None  #: device index of host sample 0 (None: not started)
        self.next_kd = 0  #: device index of the next sample to return
        self.pending: dict[int, wire.Sensor] = {}
        self.last_rx_ns: int | None = None  #: kernel receipt of the newest valid frame
        self._last_seq: int | None = None
        self._ref = 0  #: device index the epoch tracker counts from
        self._win = [_INF, _INF]  #: minimum of rx - (k - ref) dt: previous, current window
        self._win_start = 0
        self._boot_rx = 0  #: receipt of the first frame of this boot
        self._state_ns = 0
        self._resend: tuple[int, int] = (-1, 0)  #: (device index asked for, when)
        self._gap: tuple[int, int] = (-1, 0)  #: (device index missing, since)
        self._vel = Differentiator(rate_hz)
        self.frames = 0
        self.bad_frames = 0
        self.lost_frames = 0
        self.duplicates = 0
        self.resend_requests = 0
        self.resent_frames = 0
        self.skipped_samples = 0
        self.restarts = 0
        self.truncated_currents = 0

    def __repr__(self) -> str:
        return f'UdpDriver({self.addr[0]}:{self.addr[1]})'

    @property
    def where(self) -> str:
        return f'{self.addr[0]}:{self.addr[1]}'

    # -- the contract ------------------------------------------------------------------
    def open(self) -> None:
        """Reach the device: a control frame until a valid sensor frame comes back."""
        if self.sock is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # a host stall of seconds must not overflow it (the kernel caps at rmem_max)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            s.setsockopt(socket.SOL_SOCKET, wire.SO_TIMESTAMPNS, 1)
            s.bind(('127.0.0.1' if self.addr[0] in ('127.0.0.1', 'localhost') else '', 0))
            s.connect(self.addr)
            s.setblocking(False)
            self.sock = s
        end = time.monotonic() + self.connect_timeout_s
        while time.monotonic() < end:
            self._control(quiet=True)
            select.select([self.sock], [], [], 0.01)
            try:
                if self._drain():
                    return
            except DriverError:
                time.sleep(0.01)  # nothing listens yet: keep trying until the timeout
        msg = (f'no valid sensor frame from {self.where} within {self.connect_timeout_s:g} s '
               '(device off or not listening?)')
        raise DriverError(msg)

    def start(self) -> int:
        """Adopt the device's numbering: pick ``k0`` (see the module doc), wait until one
        period before its frame is due and return the host's time of sample 0 (monotonic
        ns): a timer started now with period M dt fires as each message's last frame is
        due."""
        if self.sock is None:
            msg = 'start before open'
            raise DriverError(msg)
        self.k0 = None
        self._drain()
        # the epoch from two windows of frames: the first ones a device sends come late
        end = time.monotonic_ns() + self.sensor_timeout_ns + 2 * _WINDOW_NS
        while time.monotonic_ns() < end and not (
                self._alive(time.monotonic_ns())
                and (self.last_rx_ns or 0) - self._boot_rx >= 2 * _WINDOW_NS):
            select.select([self.sock], [], [], 0.002)
            self._drain()
        now = time.monotonic_ns()
        if not self._alive(now):
            msg = f'no valid sensor frame from {self.where} at start'
            raise DriverError(msg)
        base = self._base()
        due = self._ref + -(-(now - base) // self.dt_ns)  # the next frame not yet due
        m = self.batch
        k0 = -(-(due + 1) // m) * m
        self.k0, self.next_kd = k0, k0
        self.pending.clear()
        self._gap = self._resend = (-1, 0)
        epoch = self.epoch_mono_ns
        wake = epoch - self.dt_ns
        while (now := time.monotonic_ns()) < wake:
            time.sleep((wake - now) * 1e-9)
        return epoch

    @property
    def epoch_mono_ns(self) -> int:
        """The host's time of host sample 0 (monotonic ns), tracking the device's clock."""
        return self._base() + ((self.k0 or 0) - self._ref) * self.dt_ns

    def send(self, horizon: Horizon) -> None:
        """The horizon (host sample indices) as a command frame in device indices."""
        if self.k0 is None:
            msg = 'send before start'
            raise DriverError(msg)
        currents = horizon.currents
        if len(currents) > wire.MAX_CURRENTS:
            self.truncated_currents += len(currents) - wire.MAX_CURRENTS
            currents = currents[:wire.MAX_CURRENTS]
        self._send(horizon.answered + self.k0, horizon.first + self.k0, currents)

    def read(self, until: int) -> list[Reading]:
        """Every sample from the last one returned to host sample ``until``, in order."""
        if self.sock is None or self.k0 is None:
            msg = 'read before open and start'
            raise DriverError(msg)
        self._drain()
        now = time.monotonic_ns()
        target = self.k0 + until
        # wait only for the frames up to the newest message end: a device that sends a
        # message's frames together sends the later ones with the next message
        m = self.batch
        wait_for = self.k0 + ((until + 1) // m) * m - 1
        if self.next_kd <= wait_for:
            deadline = now + self.frame_wait_ns
            while True:
                missing = self._first_missing(wait_for)
                if missing is None:
                    break
                if self.pending and max(self.pending) > missing:
                    self._ask_resend(missing, now)
                if now >= deadline:
                    break
                select.select([self.sock], [], [], (deadline - now) * 1e-9)
                self._drain()
                now = time.monotonic_ns()
        out = []
        pending, k0 = self.pending, self.k0
        while self.next_kd <= target:
            f = pending.pop(self.next_kd, None)
            if f is None:
                if not self._give_up(self.next_kd, now):
                    break
                self.skipped_samples += 1
                self._gap = (self.next_kd + 1, self._gap[1])  # (the rest of this gap too)
                self.next_kd += 1
                continue
            out.append(self._reading(f, k0))
            self.next_kd += 1
        if not self.enabled and now - self._state_ns >= _STATE_REPEAT_NS:
            self._control(quiet=True)
        if not out and not self._alive(now):
            age = ((now - self.last_rx_ns) * 1e-6 if self.last_rx_ns is not None
                   else math.inf)
            msg = f'no valid sensor frame from {self.where} for {age:.1f} ms'
            raise DriverError(msg)
        return out

    def safe(self) -> None:
        """ENABLE = 0: the device holds 0 A until ``enable``; never raises."""
        self.enabled = False
        self._control(quiet=True)

    def enable(self) -> None:
        """ENABLE = 1: the device applies horizons again (the next one it gets)."""
        self.enabled = True
        self._control(quiet=True)

    def close(self) -> None:
        if self.sock is not None:
            self.safe()
            self.sock.close()
            self.sock = None

    def stats(self) -> dict[str, int]:
        """Frames received, dropped (bad), lost (sequence gaps), and the recovery counts."""
        return {'frames': self.frames, 'bad_frames': self.bad_frames,
                'lost_frames': self.lost_frames, 'duplicate_frames': self.duplicates,
                'resend_requests': self.resend_requests, 'resent_frames': self.resent_frames,
                'skipped_samples': self.skipped_samples, 'restarts': self.restarts,
                'truncated_currents': self.truncated_currents}

    # -- frames out --------------------------------------------------------------------
    def _send(self, answered: int = -1, first: int = 0, currents: Any = (),
              resend: int = -1, quiet: bool = False) -> None:
        if self.sock is None:
            if quiet:
                return
            msg = 'driver not open'
            raise DriverError(msg)
        self.seq += 1
        try:
            self.sock.send(wire.pack_command(self.seq, answered, first, currents,
                                             self.enabled, resend))
        except OSError as exc:
            if not quiet:
                msg = f'send to {self.where} failed: {exc}'
                raise DriverError(msg) from exc

    def _control(self, quiet: bool) -> None:
        self._state_ns = time.monotonic_ns()
        self._send(quiet=quiet)

    def _ask_resend(self, kd: int, now: int) -> None:
        asked, when = self._resend
        if asked == kd and now - when < _RESEND_AFTER_NS:
            return
        self._resend = (kd, now)
        self.resend_requests += 1
        self._send(resend=kd, quiet=True)

    # -- frames in ---------------------------------------------------------------------
    def _alive(self, now: int) -> bool:
        return self.last_rx_ns is not None and now - self.last_rx_ns <= self.sensor_timeout_ns

    def _base(self) -> int:
        b = min(self._win)
        return int(b) if b != _INF else time.monotonic_ns()

    def _drain(self) -> bool:
        """Receive every pending frame; True if a valid one was among them."""
        sock = self.sock
        if sock is None:
            return False
        got = False
        offset = time.time_ns() - time.monotonic_ns()
        while True:
            try:
                data, anc, _flags, _addr = sock.recvmsg(wire.SENSOR_SIZE + 1, wire.RX_ANCILLARY)
            except (BlockingIOError, InterruptedError):
                return got
            except OSError as exc:  # ConnectionRefused: nothing listens at the port
                if got:
                    return got
                msg = f'receive from {self.where} failed: {exc}'
                raise DriverError(msg) from exc
            rx = wire.kernel_rx_ns(anc, offset)
            if rx is None:
                rx = time.monotonic_ns()
            try:
                f = wire.unpack_sensor(data)
            except wire.FrameError:
                self.bad_frames += 1
                continue
            self._frame(f, rx)
            got = True

    def _frame(self, f: wire.Sensor, rx: int) -> None:
        if f.boot != self.boot:
            self._new_boot(f, rx)
        self.frames += 1
        self.last_rx_ns = rx if self.last_rx_ns is None else max(rx, self.last_rx_ns)
        if f.resent:
            self.resent_frames += 1
        else:
            last = self._last_seq
            if last is not None:
                gap = (f.seq - last) & 0xFFFFFFFF
                if 1 < gap < 0x80000000:
                    self.lost_frames += gap - 1
                if gap >= 0x80000000:  # older than the newest (reordered): no new maximum
                    gap = 0
                if gap:
                    self._last_seq = f.seq
            else:
                self._last_seq = f.seq
            v = rx - (f.k - self._ref) * self.dt_ns
            if rx - self._win_start > _WINDOW_NS:
                self._win = [self._win[1], v]
                self._win_start = rx
            elif v < self._win[1]:
                self._win[1] = v
        if self.k0 is not None:
            if f.k in self.pending or (f.resent and f.k < self.next_kd):
                self.duplicates += 1
            elif f.k >= self.next_kd:
                self.pending[f.k] = f

    def _new_boot(self, f: wire.Sensor, rx: int) -> None:
        """A device (re)started: its numbering starts again.  Once started, the host keeps
        its own sample count: the new frames are placed at the host sample of their arrival
        (or the next one with the same message phase), the samples of the outage left out."""
        started = self.k0 is not None
        if self.boot is not None:
            self.restarts += 1
        old_next = (self.next_kd - self.k0) if started else 0
        n_host = -(-(rx - self.epoch_mono_ns) // self.dt_ns) if started else 0
        self.boot, self._last_seq, self._boot_rx = f.boot, None, rx
        self._ref, self._win, self._win_start = f.k, [_INF, float(rx)], rx
        self.pending.clear()
        self._gap = self._resend = (-1, 0)
        if started:
            m = self.batch
            n = max(n_host, old_next)
            n += (f.k - n) % m  # the same message phase in both numberings
            self.k0 = f.k - n
            self.next_kd = f.k
            self.skipped_samples += n - old_next

    def _first_missing(self, target: int) -> int | None:
        pending = self.pending
        for kd in range(self.next_kd, target + 1):
            if kd not in pending:
                return kd
        return None

    def _give_up(self, kd: int, now: int) -> bool:
        """True once frame ``kd`` has been missing, with later ones in, for the timeout."""
        if not self.pending or max(self.pending) < kd:
            return False
        missing, since = self._gap
        if missing != kd:
            self._gap = (kd, now)
            return False
        return now - since > self.sensor_timeout_ns

    def _reading(self, f: wire.Sensor, k0: int) -> Reading:
        x2 = f.x2 if math.isfinite(f.x2) else self._vel(f.x1)
        s = self.safety
        if s is not None:  # the device's limits, on the node's counters
            c = s.counters
            c.limited += 1
            bits = f.limits
            flags = ''
            if bits & 1:
                c.saturated += 1
                flags = 'saturated'
            if bits & 2:
                c.position_limited += 1
                flags = 'position_limit'
            if bits & 4:
                c.velocity_limited += 1
                flags = 'velocity_limit'
            s.flags = flags
        return Reading(f.k - k0, f.x1, x2, f.x3, f.applied, f.source, f.truth,
                       wire.fault_names(f.faults) if f.faults else ())
