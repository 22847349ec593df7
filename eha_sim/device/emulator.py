"""``eha_emulator`` — a device emulator: the plant model (``eha_sim.plant.Plant``) in real time
behind the UDP wire format of ``eha_sim.device.wire``, so the driver node can be tested as if it
talked to hardware.  Not a ROS node.

Every sample (``rate_hz`` of the params file's ``eha_sim`` section, wall clock): send the
sensor frame of the current state to the address the newest command came from, take the
newest valid command received (0 A if ENABLE is off or none came for ``DEVICE_TIMEOUT_S``;
clamped to +-``i_max``), integrate one sample period with it.  A late wake-up integrates
through the missed samples (counted).  Test hooks: ``--fault-after S`` raises a device fault
bit, ``--corrupt-every N`` sends every N-th frame with a bad CRC, ``--mute-after S`` stops
sending (a pulled cable).

    eha_emulator --params config/eha.yaml --port 47800 [--set eha_sim.seed=3]

Exit codes: 0 (SIGINT/SIGTERM or ``--duration`` elapsed), 2 bad parameters.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import time
from typing import Any

from eha_control import params as P
from eha_sim.config import plant_config
from eha_sim.device import wire
from eha_sim.plant import Plant

__all__ = ['Emulator', 'main']


class Emulator:
    def __init__(self, values: dict[str, Any], host: str, port: int) -> None:
        self.cfg = plant_config(values)
        self.plant = Plant(self.cfg)
        self.dt = 1.0 / self.cfg.rate_hz
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.client: Any = None
        self.current = 0.0
        self._cmd_t = -1.0
        self.seq = 0
        self.stats = {'samples': 0, 'missed': 0, 'commands': 0, 'bad_frames': 0,
                      'sent': 0, 'timeouts': 0}
        self.faults = 0
        self._timed_out = True

    def _receive(self, now: float) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(256)
            except BlockingIOError:
                return
            except OSError:
                return
            try:
                c = wire.unpack_command(data)
            except wire.FrameError:
                self.stats['bad_frames'] += 1
                continue
            self.client = addr
            self.stats['commands'] += 1
            lim = self.cfg.i_max
            self.current = max(-lim, min(lim, c.current)) if c.enable else 0.0
            self._cmd_t = now
            self._timed_out = False

    def _send(self, corrupt: bool) -> None:
        if self.client is None:
            return
        p = self.plant
        x = p.x
        t = p.t
        y = p.measure()
        truth = (x[0], x[1], x[2], p.cfg.load.amplitude(t), p.tau_l(t, x[0]))
        self.seq += 1
        frame = wire.pack_sensor(self.seq, p.k, y, self.current, self.faults, truth)
        if corrupt:
            frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
        try:
            self.sock.sendto(frame, self.client)
            self.stats['sent'] += 1
        except OSError:
            pass

    def run(self, duration: float, fault_after: float, corrupt_every: int,
            mute_after: float, stop: list[int]) -> None:
        t0 = time.monotonic()
        k = 0
        while not stop:
            target = t0 + k * self.dt
            now = time.monotonic()
            if target > now:
                time.sleep(target - now)  # (no busy wait: the machine is shared)
                now = time.monotonic()
            elapsed = now - t0
            if duration and elapsed >= duration:
                return
            if fault_after and elapsed >= fault_after:
                self.faults |= 4
            if not (mute_after and elapsed >= mute_after):
                n = self.stats['samples'] + 1
                self._send(bool(corrupt_every) and n % corrupt_every == 0)
            self._receive(now)
            if not self._timed_out and now - self._cmd_t > wire.DEVICE_TIMEOUT_S:
                self.current = 0.0  # the device's own watchdog
                self._timed_out = True
                self.stats['timeouts'] += 1
            self.plant.advance(self.current if not self.faults else 0.0)
            self.stats['samples'] += 1
            k += 1
            behind = int((time.monotonic() - t0) / self.dt) - k
            if behind > 0:  # woke up late by whole periods: integrate through them
                for _ in range(behind):
                    self.plant.advance(self.current if not self.faults else 0.0)
                k += behind
                self.stats['missed'] += behind


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='eha_emulator', description='EHA device emulator on UDP')
    ap.add_argument('--params', metavar='FILE', help="params YAML (its 'eha_sim' section)")
    ap.add_argument('--set', action='append', default=[], metavar='eha_sim.PARAM=VALUE')
    ap.add_argument('--host', default='127.0.0.1')
    ap.add_argument('--port', type=int, default=47800)
    ap.add_argument('--duration', type=float, default=0.0, help='stop after S s (0: never)')
    ap.add_argument('--fault-after', type=float, default=0.0, metavar='S',
                    help='raise the valve-amplifier fault bit after S s (test hook)')
    ap.add_argument('--corrupt-every', type=int, default=0, metavar='N',
                    help='send every N-th sensor frame with a bad CRC (test hook)')
    ap.add_argument('--mute-after', type=float, default=0.0, metavar='S',
                    help='stop sending sensor frames after S s (test hook)')
    ap.add_argument('--stats', metavar='FILE', help='write counters as JSON here at exit')
    return ap


def main(argv: list[str] | None = None) -> int:
    opts = build_parser().parse_args(argv)
    try:
        values = P.load_params(opts.params)
        for s in opts.set:
            P.parse_override(s, values)
    except P.ParamError as exc:
        print(f'eha_emulator: {exc}', file=sys.stderr)
        return 2
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: stop.append(signum))
    emu = Emulator(values['eha_sim'], opts.host, opts.port)
    print(f'eha_emulator: {opts.host}:{opts.port} UDP, {emu.cfg.rate_hz:g} Hz, '
          f'i_max {emu.cfg.i_max:g} A, load case {emu.cfg.load.case}', file=sys.stderr,
          flush=True)
    try:
        emu.run(opts.duration, opts.fault_after, opts.corrupt_every, opts.mute_after, stop)
    finally:
        print(f'eha_emulator: stopped: {json.dumps(emu.stats)}', file=sys.stderr, flush=True)
        if opts.stats:
            with open(opts.stats, 'w', encoding='utf-8') as f:
                json.dump(emu.stats, f)
        emu.sock.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
