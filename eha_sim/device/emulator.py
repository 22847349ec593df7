"""``eha_emulator`` — a device emulator: the plant model (``eha_sim.plant.Plant``) on its own
1 kHz clock behind the UDP wire format of ``eha_sim.device.wire`` (version 2: commands as
horizons), so the driver node can be tested as if it talked to hardware.  Not a ROS node.

It is the device the driver contract (``eha_sim.driver``) describes:

* **its own sample clock**: sample k is at ``t_k = t_0 + k dt`` (``rate_hz`` of the params
  file's ``eha_sim`` section, CLOCK_MONOTONIC), numbered from the emulator's start; it
  sleeps to the grid of the messages' last samples (``--wake-every``, default
  ``samples_per_message``: the host reads no sooner) and decides the samples due then;
* **horizons**: every command frame's horizon goes into an ``eha_sim.horizon.HorizonBuffer``
  (the same logic as the sim's) with its **receipt time**, taken by the kernel
  (SO_TIMESTAMPNS) when the datagram arrived, not when this process got round to reading
  it.  Sample k gets the element of the newest horizon received by ``t_k``, no more than
  ``command_timeout`` before it; none: the watchdog's 0 A, latched.  After a stall of this
  process (a late wake-up, SIGSTOP) the samples it slept through are decided one by one at
  their own times, with the commands that had arrived by then, so they get exactly what a
  device that never stalls would have applied; their frames go out late, none is skipped;
* the ENABLE bit of each command sets the safe state (``disable()``, 0 A, horizons dropped)
  or leaves it (``enable()``) at the command's receipt;
* **limits**: every sample's current passes ``eha_sim.safety.SafetyLayer.limit`` (i_max,
  position and velocity limits) with the measured x1, x2;
* one sensor frame per sample (sample index, x1, x2, x3, the current applied, its source,
  the limits that cut it, fault bits, ground truth) to the address the newest command came
  from; the last ``wire.RING`` frames are kept and sent again on a ``resend`` request (at
  the next wake-up).

The delay, samples per message (for the fresh/buffered count), the plant and ``i_max`` come
from the ``eha_sim`` section; ``command_timeout``, ``safe_current``, ``position_min``,
``position_max`` and ``velocity_limit`` (the plant node's own safety parameters) from the
same section or ``--set eha_sim.NAME=V`` (``eha run --plant emulator`` passes the values it
gives the driver node).

Test hooks: ``--fault-after S`` raises the valve-amplifier fault bit (the device then holds
0 A, safe), ``--corrupt-every N`` sends every N-th frame with a bad CRC, ``--mute-after S``
stops sending (a pulled cable), ``--clock-ppm P`` runs the sample clock P ppm fast (negative:
slow) against the host's.

    eha_emulator --params config/eha.yaml --port 47800 [--set eha_sim.seed=3]

Exit codes: 0 (SIGINT/SIGTERM or ``--duration`` elapsed), 2 bad parameters.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import random
import signal
import socket
import sys
import time
from collections import deque
from typing import Any

from eha_control import params as P
from eha_control.params.node_local import DEVICE_SAFETY, SAFETY_EXTRAS
from eha_sim.config import plant_config
from eha_sim.device import wire
from eha_sim.horizon import SOURCES, UNCOVERED, HorizonBuffer
from eha_sim.plant import Plant
from eha_sim.safety import SafetyConfig, SafetyLayer

__all__ = ['Emulator', 'build_parser', 'main', 'safety_config']

_VALVE_AMPLIFIER_FAULT = 4


def safety_config(values: dict[str, Any]) -> SafetyConfig:
    """The device's limits from one ``eha_sim`` section: ``i_max`` and the plant node's
    safety parameters it applies itself (``DEVICE_SAFETY``; their defaults where unset)."""
    d = {e.name: values.get(e.name, e.default) for e in SAFETY_EXTRAS
         if e.name in DEVICE_SAFETY}
    return SafetyConfig(i_max=values['i_max'], command_timeout_s=d['command_timeout'],
                        safe_current=d['safe_current'], position_min=d['position_min'],
                        position_max=d['position_max'], velocity_limit=d['velocity_limit'])


class Emulator:
    """The device (see the module doc).  ``run`` is its loop; ``stats`` its counters."""

    def __init__(self, values: dict[str, Any], host: str = '127.0.0.1', port: int = 0, *,
                 clock_ppm: float = 0.0, boot: int | None = None) -> None:
        self.cfg = plant_config(values)
        self.plant = Plant(self.cfg)
        self.safety_cfg = safety_config(values)
        self.safety = SafetyLayer(self.safety_cfg)
        self.dt_nominal_ns = round(1e9 / self.cfg.rate_hz)
        #: the sample period on the host's clock (``clock_ppm`` fast: shorter)
        self.period_ns = self.dt_nominal_ns / (1.0 + clock_ppm * 1e-6)
        self.device = HorizonBuffer(int(values['command_delay']),
                                    int(values['samples_per_message']),
                                    round(self.safety_cfg.command_timeout_s * 1e9),
                                    uncovered=self.safety_cfg.safe_current)
        self.boot = boot if boot is not None else random.getrandbits(32) or 1
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setsockopt(socket.SOL_SOCKET, wire.SO_TIMESTAMPNS, 1)
        s.bind((host, port))
        s.setblocking(False)
        self.sock = s
        self.client: Any = None
        self.queue: deque[tuple[int, wire.Command]] = deque()  #: (rx ns, command), by rx
        #: the last RING samples' sensor-frame fields, for resend requests
        self.ring: deque[tuple[Any, ...]] = deque(maxlen=wire.RING)
        self.seq = 0
        self.faults = 0
        self.k = 0  #: the next sample
        self.t0_ns = 0
        self.stats: dict[str, Any] = {
            'samples': 0, 'late_wakeups': 0, 'max_lateness_s': 0.0, 'commands': 0,
            'horizons': 0, 'bad_frames': 0, 'sent': 0, 'resend_requests': 0, 'resent': 0,
            'send_errors': 0, 'no_rx_stamp': 0, 'boot': self.boot,
            'last_trip_after_rx_s': None}
        self._last_source = -1

    @property
    def port(self) -> int:
        """The UDP port it listens on."""
        return int(self.sock.getsockname()[1])

    def sample_time(self, k: int) -> int:
        """Sample k's time on CLOCK_MONOTONIC [ns]."""
        return self.t0_ns + round(k * self.period_ns)

    # -- commands ----------------------------------------------------------------------
    def _receive(self) -> None:
        """Take every datagram waiting, with its kernel receipt time, into the queue."""
        offset = time.time_ns() - time.monotonic_ns()
        sock, stats = self.sock, self.stats
        while True:
            try:
                data, anc, _flags, addr = sock.recvmsg(wire.command_size(wire.MAX_CURRENTS)
                                                       + 1, wire.RX_ANCILLARY)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            rx = wire.kernel_rx_ns(anc, offset)
            if rx is None:
                stats['no_rx_stamp'] += 1
                rx = time.monotonic_ns()
            try:
                c = wire.unpack_command(data)
            except wire.FrameError:
                stats['bad_frames'] += 1
                continue
            self.client = addr
            stats['commands'] += 1
            if c.resend >= 0:
                self._resend(c.resend)
            self.queue.append((rx, c))

    def _take(self, t_ns: int) -> None:
        """Apply the commands that had arrived by ``t_ns``, in order of arrival."""
        q, dev = self.queue, self.device
        while q and q[0][0] <= t_ns:
            rx, c = q.popleft()
            if not c.enable or self.faults:
                if not dev.disabled:
                    dev.disable()
            elif dev.disabled:
                dev.enable()
            if c.currents and dev.receive(c.answered, c.first, c.currents, rx):
                self.stats['horizons'] += 1

    # -- samples -----------------------------------------------------------------------
    def _sample(self, k: int, t_ns: int, corrupt_every: int, mute: bool) -> None:
        """Sample k at its time: measure, decide the current, send the frame, integrate."""
        self._take(t_ns)
        p, dev, safety = self.plant, self.device, self.safety
        if self.faults and not dev.disabled:
            dev.disable()  # an amplifier fault: the valve cannot be driven
        x, t = p.x, p.t
        y = p.measure()
        newest = dev.newest()
        u, source = dev.current_for(k, t_ns)
        if source == UNCOVERED and self._last_source != UNCOVERED and newest is not None:
            # the watchdog tripped: how long after the newest command's receipt
            self.stats['last_trip_after_rx_s'] = (t_ns - newest.rx_ns) * 1e-9
        self._last_source = source
        c = safety.counters
        before = (c.saturated, c.position_limited, c.velocity_limited)
        u = safety.limit(u, y[0], y[1])
        limits = (int(c.saturated > before[0]) | int(c.position_limited > before[1]) << 1
                  | int(c.velocity_limited > before[2]) << 2)
        truth = (x[0], x[1], x[2], p.cfg.load.amplitude(t), p.tau_l(t, x[0]))
        self.seq += 1
        fields = (self.seq, self.boot, k, y, u, source, self.faults, truth,
                  not dev.disabled, limits)
        self.ring.append(fields)
        if not mute:
            self._send(fields, corrupt_every)
        p.advance(u)
        self.stats['samples'] += 1

    def _send(self, fields: tuple[Any, ...], corrupt_every: int, resent: bool = False) -> None:
        if self.client is None:
            return
        seq, boot, k, y, u, source, faults, truth, enabled, limits = fields
        frame = wire.pack_sensor(seq, boot, k, y, u, source, faults, truth, enabled=enabled,
                                 limits=limits, resent=resent)
        n = self.stats['sent'] + 1
        if corrupt_every and n % corrupt_every == 0:
            frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
        try:
            self.sock.sendto(frame, self.client)
            self.stats['sent'] = n
        except OSError:
            self.stats['send_errors'] += 1

    def _resend(self, k_from: int) -> None:
        self.stats['resend_requests'] += 1
        for fields in self.ring:
            if fields[2] >= k_from:
                self._send(fields, self._corrupt_every, resent=True)
                self.stats['resent'] += 1

    _corrupt_every = 0

    # -- the loop ----------------------------------------------------------------------
    def step(self, now_ns: int, *, fault_ns: int | None = None, mute_ns: int | None = None,
             corrupt_every: int = 0) -> int:
        """Decide every sample whose time has come by ``now_ns``, each at its own time with
        the commands received by then (after a stall: what a device that never stalls would
        have applied); returns how many."""
        n = 0
        while (t_k := self.sample_time(self.k)) <= now_ns:
            if fault_ns is not None and t_k >= fault_ns:
                self.faults |= _VALVE_AMPLIFIER_FAULT
            self._sample(self.k, t_k, corrupt_every, mute_ns is not None and t_k >= mute_ns)
            self.k += 1
            n += 1
        return n

    def run(self, duration: float = 0.0, fault_after: float = 0.0, corrupt_every: int = 0,
            mute_after: float = 0.0, stop: list[int] | None = None,
            wake_every: int | None = None) -> None:
        """Run the sample clock until ``stop`` is non-empty or ``duration`` [s] elapsed.

        It wakes at the time of every ``wake_every``-th sample (default: the last sample of
        each message, ``samples_per_message``; 1: every sample, as firmware would) and
        decides the samples due by then, each at its own time (``step``): the currents
        are the same either way, since commands carry their receipt times; only the frames
        of a message go out together, when the host wakes to read them anyway, for a fifth
        of the wake-ups at 5 samples per message."""
        stop = stop if stop is not None else []
        every = self.device.batch if wake_every is None else max(1, wake_every)
        self._corrupt_every = corrupt_every
        self.t0_ns = time.monotonic_ns()
        end = self.t0_ns + round(duration * 1e9) if duration else None
        fault_ns = self.t0_ns + round(fault_after * 1e9) if fault_after else None
        mute_ns = self.t0_ns + round(mute_after * 1e9) if mute_after else None
        while not stop:
            k = self.k
            target = self.sample_time(k + (every - 1 - k % every))
            now = time.monotonic_ns()
            if target > now:
                time.sleep((target - now) * 1e-9)  # (no busy wait: the machine is shared)
                now = time.monotonic_ns()
                if now < target:
                    continue
            if end is not None and now >= end:
                return
            late = now - target  # this process's own stall (scheduling, SIGSTOP)
            if late >= self.dt_nominal_ns:
                self.stats['late_wakeups'] += 1
            if late * 1e-9 > self.stats['max_lateness_s']:
                self.stats['max_lateness_s'] = late * 1e-9
            self._receive()
            self.step(now, fault_ns=fault_ns, mute_ns=mute_ns, corrupt_every=corrupt_every)

    def summary(self) -> dict[str, Any]:
        """The counters, the samples by source, the watchdog and the limits."""
        out = dict(self.stats)
        out.update(self.device.summary())
        out.update({k: v for k, v in self.safety.counters.as_dict().items()
                    if k in ('saturated', 'position_limited', 'velocity_limited')})
        out['stroke_contacts'] = self.plant.stroke_contacts
        return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='eha_emulator', description='EHA device emulator on UDP')
    ap.add_argument('--params', metavar='FILE', help="params YAML (its 'eha_sim' section)")
    ap.add_argument('--set', action='append', default=[], metavar='eha_sim.PARAM=VALUE',
                    help='override a parameter of the eha_sim section, its node-local '
                    'safety parameters (command_timeout, position_min, ...) included')
    ap.add_argument('--host', default='127.0.0.1')
    ap.add_argument('--port', type=int, default=47800)
    ap.add_argument('--duration', type=float, default=0.0, help='stop after S s (0: never)')
    ap.add_argument('--fault-after', type=float, default=0.0, metavar='S',
                    help='raise the valve-amplifier fault bit after S s (test hook)')
    ap.add_argument('--corrupt-every', type=int, default=0, metavar='N',
                    help='send every N-th sensor frame with a bad CRC (test hook)')
    ap.add_argument('--mute-after', type=float, default=0.0, metavar='S',
                    help='stop sending sensor frames after S s (test hook)')
    ap.add_argument('--clock-ppm', type=float, default=0.0, metavar='P',
                    help='run the sample clock P ppm fast against the host (test hook)')
    ap.add_argument('--wake-every', type=int, default=0, metavar='N',
                    help='wake at every N-th sample (0: once per message, '
                    'samples_per_message; 1: every sample, as firmware would)')
    ap.add_argument('--realtime-priority', type=int, default=0, metavar='P',
                    help='run under SCHED_FIFO at this priority (1-98), as firmware would '
                    'not be preempted by the host\'s load; 0: normal scheduling')
    ap.add_argument('--stats', metavar='FILE', help='write counters as JSON here at exit')
    return ap


def main(argv: list[str] | None = None) -> int:
    opts = build_parser().parse_args(argv)
    try:
        values = P.load_params(opts.params, node_local=True)
        for s in opts.set:
            if not s.startswith('eha_sim.'):
                msg = f'--set {s}: the emulator takes eha_sim.NAME=VALUE only'
                raise P.ParamError(msg)
            P.parse_override(s, values, node_local=True)
        emu = Emulator(values['eha_sim'], opts.host, opts.port, clock_ppm=opts.clock_ppm)
    except P.ParamError as exc:
        print(f'eha_emulator: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'eha_emulator: cannot listen on {opts.host}:{opts.port}: {exc}',
              file=sys.stderr)
        return 2
    rt = ''
    if opts.realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.realtime_priority))
            rt = f', SCHED_FIFO {opts.realtime_priority}'
        except (OSError, AttributeError) as exc:
            rt = f', SCHED_FIFO {opts.realtime_priority} refused ({exc}): normal scheduling'
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: stop.append(signum))
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1: its stack, runs on
    s = emu.safety_cfg
    print(f'eha_emulator: {opts.host}:{emu.port} UDP (wire v{wire.VERSION}), '
          f'{emu.cfg.rate_hz:g} Hz, load case {emu.cfg.load.case}, boot {emu.boot:#010x}; '
          f'horizons: delay {emu.device.delay}, {emu.device.batch} samples per message, '
          f'watchdog {s.command_timeout_s * 1e3:g} ms -> {s.safe_current:g} A; limits '
          f'|u| <= {s.i_max:g} A, x1 in [{s.position_min:g}, {s.position_max:g}] m, '
          f'|x2| <= {s.velocity_limit:g} m/s{rt}', file=sys.stderr, flush=True)
    try:
        emu.run(opts.duration, opts.fault_after, opts.corrupt_every, opts.mute_after, stop,
                wake_every=opts.wake_every or None)
    finally:
        summary = emu.summary()
        counts = ', '.join(f'{summary[f"samples_{n}"]} {n}' for n in SOURCES)
        print(f'eha_emulator: stopped after {summary["samples"]} samples ({counts}; '
              f'{summary["late_wakeups"]} wake-ups a sample late or more): {json.dumps(summary)}',
              file=sys.stderr, flush=True)
        if opts.stats:
            with open(opts.stats, 'w', encoding='utf-8') as f:
                json.dump(summary, f)
        emu.sock.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
