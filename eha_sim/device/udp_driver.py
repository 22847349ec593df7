"""``UdpDriver``: an actuator on UDP (wire format: ``eha_sim.device.wire``) behind the driver contract.

The device runs its own sample clock and sends one sensor frame per sample; ``read()`` drains
the socket (non-blocking) and returns the newest valid frame, ``write()`` sends one command
frame.  Faults, all ``DriverError`` (the plant node turns them into its safe state):

* no valid sensor frame for ``sensor_timeout_s`` (device dead, cable pulled, stalled);
* the socket reports an error (e.g. ICMP port unreachable: nothing listens at the port);
* the device's own fault bits (reported in ``Reading.faults``).

Invalid frames (size, magic, version, CRC) are dropped and counted (``bad_frames``); gaps in
the device's sequence numbers are counted as ``lost_frames``.  After a fault the driver keeps
sending (0 A, ENABLE off while the node holds the safe state) so a restarted device learns
where to send again, and ``read()`` recovers as soon as valid frames arrive.

Pure Python (sockets), no rclpy.
"""

from __future__ import annotations

import math
import socket
import time

from eha_sim.device import wire
from eha_sim.driver import Differentiator, DriverError, Reading

__all__ = ['UdpDriver']


class UdpDriver:
    supports_lockstep = False

    def __init__(self, host: str = '127.0.0.1', port: int = 47800, *, rate_hz: float = 1000.0,
                 sensor_timeout_s: float = 0.02, connect_timeout_s: float = 0.5) -> None:
        self.addr = (host, port)
        self.sensor_timeout_ns = int(sensor_timeout_s * 1e9)
        self.connect_timeout_s = connect_timeout_s
        self.sock: socket.socket | None = None
        self.seq = 0
        self.last: wire.Sensor | None = None
        self._last_ns = 0
        self.bad_frames = 0
        self.lost_frames = 0
        self.frames = 0
        self.stale_reads = 0  #: reads that found no new frame (the previous one reused)
        self._vel = Differentiator(rate_hz)
        self._stamp_ns = 0
        self._polled_ns = 0
        self._count_gaps = False

    def __repr__(self) -> str:
        return f'UdpDriver({self.addr[0]}:{self.addr[1]})'

    # -- contract --------------------------------------------------------------------
    def open(self) -> None:
        if self.sock is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
            s.bind(('127.0.0.1' if self.addr[0] in ('127.0.0.1', 'localhost') else '', 0))
            s.connect(self.addr)
            s.setblocking(False)
            self.sock = s
        end = time.monotonic() + self.connect_timeout_s
        while time.monotonic() < end:
            self._send(0.0, enable=False, quiet=True)
            time.sleep(0.01)
            try:
                if self._drain():
                    return
            except DriverError:
                pass  # nothing listens yet: keep trying until the timeout
        msg = (f'no valid sensor frame from {self.addr[0]}:{self.addr[1]} within '
               f'{self.connect_timeout_s:g} s (device off or not listening?)')
        raise DriverError(msg)

    def read(self) -> Reading:
        now = time.monotonic_ns()
        # gaps count as lost frames only while the node polls (not the backlog of a pause)
        self._count_gaps = now - self._polled_ns <= self.sensor_timeout_ns
        self._polled_ns = now
        if not self._drain():
            self.stale_reads += 1
            if self.last is None or now - self._last_ns > self.sensor_timeout_ns:
                age = (now - self._last_ns) * 1e-6 if self.last is not None else math.inf
                msg = (f'no valid sensor frame from {self.addr[0]}:{self.addr[1]} for '
                       f'{age:.1f} ms')
                raise DriverError(msg)
        f = self.last
        assert f is not None
        x2 = f.x2 if math.isfinite(f.x2) else self._vel(f.x1)
        return Reading(f.x1, x2, f.x3, f.truth, wire.fault_names(f.faults))

    def write(self, current: float) -> None:
        self._send(current, enable=True)

    def safe(self) -> None:
        self._send(0.0, enable=False, quiet=True)

    def close(self) -> None:
        if self.sock is not None:
            self.safe()
            self.sock.close()
            self.sock = None

    def stats(self) -> dict[str, int]:
        return {'frames': self.frames, 'bad_frames': self.bad_frames,
                'lost_frames': self.lost_frames, 'stale_reads': self.stale_reads}

    # -- socket ----------------------------------------------------------------------
    def _send(self, current: float, *, enable: bool, quiet: bool = False) -> None:
        if self.sock is None:
            if quiet:
                return
            msg = 'driver not open'
            raise DriverError(msg)
        self.seq += 1
        try:
            self.sock.send(wire.pack_command(self.seq, self._stamp_ns, current, enable))
        except OSError as exc:
            if not quiet:
                msg = f'send to {self.addr[0]}:{self.addr[1]} failed: {exc}'
                raise DriverError(msg) from exc

    def _drain(self) -> bool:
        """Receive every pending frame; True if a new valid one was among them."""
        got = False
        sock = self.sock
        if sock is None:
            return False
        while True:
            try:
                data = sock.recv(256)
            except BlockingIOError:
                return got
            except OSError as exc:  # ConnectionRefused: nothing listens at the port
                if got:
                    return got
                msg = f'receive from {self.addr[0]}:{self.addr[1]} failed: {exc}'
                raise DriverError(msg) from exc
            try:
                f = wire.unpack_sensor(data)
            except wire.FrameError:
                self.bad_frames += 1
                continue
            if self.last is not None:
                gap = (f.seq - self.last.seq) & 0xFFFFFFFF
                restarted = time.monotonic_ns() - self._last_ns > self.sensor_timeout_ns
                if (gap == 0 or gap > 0x7FFFFFFF) and not restarted:
                    continue  # duplicate or older (reordered): keep the newest
                if restarted:
                    gap = 1  # the device came back (its sequence started again)
                if self._count_gaps:
                    self.lost_frames += gap - 1
            self.last = f
            self.frames += 1
            self._last_ns = time.monotonic_ns()
            got = True
