"""Pure tests of the driver contract (no ROS): the wire format, the safety layer's rules, the
sim driver against the plant, the UDP driver against the emulator on loopback."""

from __future__ import annotations

import math

import pytest

from eha_control import params
from eha_sim.config import plant_config
from eha_sim.device import wire
from eha_sim.driver import Differentiator, Driver, DriverError, SimDriver
from eha_sim.horizon import BUFFERED, FRESH, IDLE, SAFE, UNCOVERED, Horizon
from eha_sim.plant import Plant
from eha_sim.safety import SafetyConfig, SafetyLayer
from eha_sim.device.udp_driver import UdpDriver


def test_wire_v2_round_trip_and_rejection():
    currents = (0.01, -0.0125, 0.0, 0.05)
    f = wire.pack_command(7, 1004, 1007, currents, True, resend=-1)
    assert len(f) == wire.command_size(4) == 44 + 8 * 4
    c = wire.unpack_command(f)
    assert (c.seq, c.enable, c.answered, c.first, c.currents, c.resend) == (
        7, True, 1004, 1007, currents, -1)
    ctl = wire.unpack_command(wire.pack_command(8, enable=False, resend=990))
    assert (ctl.enable, ctl.answered, ctl.currents, ctl.resend) == (False, -1, (), 990)
    assert len(wire.pack_command(1, 0, 1, [0.0] * wire.MAX_CURRENTS)) <= 1472  # one MTU
    with pytest.raises(ValueError, match='at most'):
        wire.pack_command(1, 0, 1, [0.0] * (wire.MAX_CURRENTS + 1))
    s = wire.pack_sensor(9, 0xDEADBEEF, 42, (0.01, -0.2, 3.0e6), 0.02, 1, 4,
                         (1.0, 2.0, 3.0, 4.0, 5.0), enabled=False, limits=2 | 4, resent=True)
    assert len(s) == wire.SENSOR_SIZE == 108
    r = wire.unpack_sensor(s)
    assert (r.seq, r.boot, r.k, r.x1, r.x2, r.x3, r.applied, r.source) == (
        9, 0xDEADBEEF, 42, 0.01, -0.2, 3.0e6, 0.02, 1)
    assert (r.enabled, r.resent) == (False, True)
    assert wire.fault_names(r.faults) == ('valve amplifier fault',)
    assert wire.limit_names(r.limits) == ('position_limit', 'velocity_limit')
    assert r.truth == (1.0, 2.0, 3.0, 4.0, 5.0)
    plain = wire.unpack_sensor(wire.pack_sensor(1, 1, 1, (0.0, math.nan, 0.0), 0.0, 3))
    assert plain.truth is None and math.isnan(plain.x2) and plain.enabled and not plain.resent
    # dropped, never used: size, CRC, magic, version, field ranges
    flip = bytearray(s)
    flip[30] ^= 1
    bad_sensor = {
        'CRC': bytes(flip), 'bytes': s[:-1], 'expected 108': s + b'\0',
        'magic': wire._seal(b'EHAC' + s[4:-4]),
        'version': wire._seal(s[:4] + (1).to_bytes(2, 'little') + s[6:-4]),
        'source code 7': wire._seal(s[:56] + bytes([7]) + s[57:-4]),
    }
    for why, b in bad_sensor.items():
        with pytest.raises(wire.FrameError, match=why):
            wire.unpack_sensor(b)
    n_field = bytearray(f)
    n_field[36] = 5  # says 5 currents, carries 4
    bad_command = {
        '76 bytes, expected 84': bytes(n_field), 'at least 44': f[:20], 'CRC': f[:-1] + bytes([f[-1] ^ 1]),
        'non-finite': wire.pack_command(1, 0, 1, [math.nan]),
        'must start after': wire.pack_command(1, 5, 5, [0.0]),
        'says 65535': f[:36] + b'\xff\xff' + f[38:],
        'magic': wire._seal(b'EHAS' + f[4:-4]),
    }
    for why, b in bad_command.items():
        with pytest.raises(wire.FrameError, match=why):
            wire.unpack_command(b)
    with pytest.raises(wire.FrameError):
        wire.unpack_command(s)  # a sensor frame is no command


def _layer(**kw):
    return SafetyLayer(SafetyConfig(**kw))


def test_safety_layer_admits_horizons_and_limits_samples():
    ms = 1_000_000
    s = _layer()
    # host side: every element saturated; nothing while the e-stop or a fault holds
    assert s.admit([0.01, 1.0, -1.0]) == [0.01, 0.05, -0.05] and s.counters.saturated == 2
    # device side, per sample: position soft limits refuse driving further out ...
    assert s.limit(0.01, 0.046, 0.0) == 0.0
    assert s.limit(-0.01, 0.046, 0.0) == -0.01
    assert s.limit(-0.01, -0.05, 0.0) == 0.0
    assert s.counters.position_limited == 2 and s.flags == 'position_limit'
    # ... the velocity limit a current in the direction of motion
    assert s.limit(0.01, 0.0, 0.6) == 0.0
    assert s.limit(-0.01, 0.0, 0.6) == -0.01 and s.flags == ''
    assert s.limit(0.2, 0.0, 0.0) == 0.05
    # e-stop latched until reset, reset refused while asserted
    assert s.estop(True) is True and s.holding
    assert s.admit([0.01]) is None and s.counters.refused_estop == 1
    assert s.reset_estop()[0] is False
    s.estop(False)
    assert s.admit([0.01]) is None
    assert s.reset_estop()[0] is True and not s.holding
    assert s.admit([0.01]) == [0.01]
    # fault: refused, cleared only after the hold-off
    s.fault('read: gone', 8 * ms)
    assert s.admit([0.01]) is None and s.state() == 'fault'
    assert not s.clear_fault(9 * ms)
    assert s.clear_fault(8 * ms + 500 * ms)
    assert s.admit([0.01]) == [0.01]
    s.reject('malformed')
    s.reject('malformed')
    assert s.status()['rejected_total'] == 2


def test_sim_driver_is_the_plant_behind_a_device():
    """``SimDriver.read`` measures, applies the device's current for the sample (a horizon's
    element, through the per-sample limits) and integrates: the plant, sample by sample."""
    from eha_sim.horizon import FRESH, IDLE, HorizonBuffer

    cfg = plant_config(params.load_params(None)['eha_sim'])
    device = HorizonBuffer(delay=1, batch=1)
    d = SimDriver(cfg, device, _layer(), lambda k: None)
    assert isinstance(d, Driver)
    p = Plant(cfg)
    for k in range(50):
        u = 0.01 * math.sin(k / 5)
        if k:
            d.send(Horizon(k - 1, k, (u,), 0))
        (r,) = d.read(k)
        y = p.measure()
        assert (r.k, r.x1, r.x2, r.x3) == (k, *y) and r.truth[:3] == p.x
        assert (r.applied, r.source) == ((u, FRESH) if k else (0.0, IDLE))
        p.advance(r.applied)
    d.safe()
    (r,) = d.read(50)
    assert r.applied == 0.0 and d.read(50) == []


def test_differentiator():
    dv = Differentiator(1000.0, cutoff_hz=200.0)
    for k in range(200):
        v = dv(0.1 * k / 1000.0)
    assert v == pytest.approx(0.1, rel=1e-6)


# -- the device path: the emulator and the UDP driver on loopback --------------------------

DT_NS = 1_000_000


def _device_values(batch=5, delay=3, **kw):
    values = params.load_params(None)['eha_sim']
    values.update(samples_per_message=batch, command_delay=delay, noise=False, **kw)
    return values


class _Device:
    """``eha_emulator`` in a process of its own (as the device is), on a loopback port: a
    free one, or ``port``; ``opts`` are its test hooks (``--corrupt-every 7`` ...)."""

    def __init__(self, batch=5, delay=3, port=0, *opts):
        import os
        import re
        import subprocess
        import sys
        from pathlib import Path

        from eha_control.cli.bringup import die_with_parent

        repo = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [repo] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
        cmd = [sys.executable, '-m', 'eha_sim.device.emulator', '--port', str(port),
               '--set', f'eha_sim.samples_per_message={batch}',
               '--set', f'eha_sim.command_delay={delay}', '--set', 'eha_sim.noise=false',
               *map(str, opts)]
        self.proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True,
                                     preexec_fn=die_with_parent)
        line = self.proc.stderr.readline()
        got = re.search(r'127\.0\.0\.1:(\d+) UDP', line)
        assert got, line + self.proc.stderr.read()
        self.port = int(got.group(1))

    def stop(self):
        """SIGINT; its final counters (the line it prints at exit)."""
        import json
        import signal

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rest = self.proc.communicate(timeout=10)[1]
        except Exception:  # noqa: BLE001 - a hung emulator: end it, report nothing
            self.proc.kill()
            self.proc.wait(5)
            return {}
        tail = rest[rest.rfind('{'):] if '{' in rest else '{}'
        return json.loads(tail)


def _u(k):
    """A current that names its sample: the device must apply u(k) at host sample k."""
    return 1e-4 * ((k % 11) - 5)


class _Host:
    """The plant node's part, without ROS: wake once per message on the device's clock
    (``UdpDriver.start``/``epoch_mono_ns``), read, answer each message with a horizon of
    u(k) (``_u``) at once."""

    def __init__(self, d, batch, delay, horizon=20):
        self.d, self.batch, self.delay, self.horizon = d, batch, delay, horizon
        self.readings = []
        self.errors = 0
        self.max_pending = 0
        self.pending = []  #: frames held after each read (arrived, not yet due)
        self.full_waits = 0

    def run(self, messages, on_error=None):
        import time

        d, m = self.d, self.batch
        if d.k0 is None:
            d.start()
        t = time.monotonic_ns()
        for _ in range(messages):
            t += m * DT_NS
            while (now := time.monotonic_ns()) < t:
                time.sleep((t - now) * 1e-9)
            due = (time.monotonic_ns() - d.epoch_mono_ns + DT_NS // 2) // DT_NS
            t_read = time.monotonic_ns()
            try:
                rs = d.read(due)
            except DriverError:
                self.errors += 1
                if on_error is not None:
                    on_error()
                continue
            if time.monotonic_ns() - t_read >= d.frame_wait_ns:
                self.full_waits += 1
            self.max_pending = max(self.max_pending, len(d.pending))
            self.pending.append(len(d.pending))
            self.readings += rs
            for r in rs:
                if (r.k + 1) % m == 0:
                    first = r.k + self.delay
                    try:
                        d.send(Horizon(r.k, first,
                                       tuple(_u(first + i) for i in range(self.horizon)), 0))
                    except DriverError:  # (the plant node: a fault, the safe state)
                        self.errors += 1
                        if on_error is not None:
                            on_error()
        return self.readings


def _check_applied(readings):
    """Every sample a horizon covered got that horizon's element for its own index."""
    covered = [r for r in readings if r.source in (FRESH, BUFFERED)]
    wrong = [(r.k, r.applied, _u(r.k)) for r in covered if r.applied != _u(r.k)]
    assert not wrong, wrong[:5]
    return covered


@pytest.mark.realtime
def test_udp_driver_adopts_the_device_numbering_and_clock():
    d_ = _Device()
    d = UdpDriver('127.0.0.1', d_.port, batch=5, sensor_timeout_s=0.05, connect_timeout_s=2.0)
    try:
        assert isinstance(d, Driver)
        d.open()
        host = _Host(d, 5, 3)
        readings = host.run(300)
    finally:
        d.close()
        d_.stop()
    ks = [r.k for r in readings]
    assert ks == list(range(len(ks))) and len(ks) >= 1400, (len(ks), ks[:3])
    assert d.k0 % 5 == 0  # message boundaries on the same samples in both numberings
    covered = _check_applied(readings)
    assert len(covered) >= 0.5 * len(readings), {s: [r.source for r in readings].count(s)
                                                 for s in range(5)}
    sources = [r.source for r in readings]
    # idle only before the first horizon arrived; no safe sample while enabled
    assert IDLE in sources and sources.index(FRESH) < 20
    assert IDLE not in sources[sources.index(FRESH):] and SAFE not in sources
    assert all(r.truth is not None and math.isfinite(r.x1) and r.faults == () for r in readings)
    assert d.lost_frames == 0 and d.bad_frames == 0 and d.skipped_samples == 0


@pytest.mark.realtime
def test_udp_driver_resend_recovers_corrupted_frames():
    d_ = _Device(5, 3, 0, '--corrupt-every', 7)
    d = UdpDriver('127.0.0.1', d_.port, batch=5, sensor_timeout_s=0.05, connect_timeout_s=2.0)
    try:
        d.open()
        readings = _Host(d, 5, 3).run(150)
    finally:
        d.close()
        d_.stop()
    ks = [r.k for r in readings]
    assert ks == list(range(len(ks))), 'a sample went missing'
    assert d.bad_frames > 0 and d.lost_frames > 0  # dropped, counted ...
    assert d.resend_requests > 0 and d.resent_frames > 0 and d.skipped_samples == 0  # ... and
    # sent again on request
    _check_applied(readings)


def test_emulator_after_a_stall_applies_what_it_would_have_applied():
    """The device decides each sample at its own time with the commands received by then:
    a process that slept through the samples (all commands queued with their receipt times)
    applies exactly what one awake at every sample does."""
    from eha_sim.device.emulator import Emulator

    ms = DT_NS

    def cmd(answered, enable=True, n=20):
        return wire.Command(0, enable, answered, answered + 2 if n else 0,
                            tuple(_u(answered + 2 + i) for i in range(n)))

    commands = [  # (receipt time, command); samples are at k ms; delay 2, 5 per message
        (5_500_000, cmd(4)), (12_200_000, cmd(9)),  # the second one late for sample 11, 12
        (40_000_000, cmd(34)),  # a gap: the watchdog trips at 23 (10 ms after 12.2 ms)
        (45_500_000, cmd(-1, enable=False, n=0)), (48_500_000, cmd(-1, n=0)),
        (50_500_000, cmd(49)),
    ]

    def emulator():
        e = Emulator(_device_values(delay=2), '127.0.0.1', 0)
        e.sock.close()
        e.t0_ns = 0
        return e

    stalled = emulator()
    stalled.queue.extend(commands)
    assert stalled.step(60 * ms) == 61
    awake = emulator()
    for now in range(0, 61 * ms, ms // 4):
        while commands and commands[0][0] <= now:
            awake.queue.append(commands.pop(0))
        awake.step(now)
    got = [(f[2], f[4], f[5]) for f in stalled.ring]  # (k, applied, source)
    assert got == [(f[2], f[4], f[5]) for f in awake.ring]
    source = {k: s for k, _u_, s in got}
    applied = {k: u for k, u, _s in got}
    # fresh: the newest horizon answers the message due for the sample (the one ending at
    # e = 5 j + 4 with e + 2 <= k); buffered: an older one (none answered 14, 19, 39, 54)
    expect = {**{k: IDLE for k in range(6)}, **{k: FRESH for k in range(6, 11)},
              11: BUFFERED, 12: BUFFERED, 13: FRESH, 14: FRESH, 15: FRESH,
              **{k: BUFFERED for k in range(16, 23)}, **{k: UNCOVERED for k in range(23, 40)},
              40: FRESH, **{k: BUFFERED for k in range(41, 46)},
              **{k: SAFE for k in range(46, 49)}, 49: UNCOVERED, 50: UNCOVERED,
              **{k: FRESH for k in range(51, 56)}, **{k: BUFFERED for k in range(56, 61)}}
    assert source == expect, [(k, source[k], expect[k]) for k in source if source[k] != expect[k]]
    assert all(applied[k] == _u(k) for k in source if source[k] in (FRESH, BUFFERED))
    assert all(applied[k] == 0.0 for k in source if source[k] not in (FRESH, BUFFERED))
    assert stalled.device.trips == 2 and stalled.stats['samples'] == 61


@pytest.mark.realtime
@pytest.mark.parametrize('ppm', [3000.0, -3000.0], ids=['device-fast', 'device-slow'])
def test_udp_driver_follows_a_device_clock_that_drifts(ppm):
    """3000 ppm: 6 ms in 2 s.  A host that kept the start's epoch would fall 6 samples
    behind a fast device (frames piling up) or wait in vain for a slow one's: the driver's
    epoch follows the device's clock to within half a sample."""
    d_ = _Device(5, 3, 0, '--clock-ppm', ppm)
    d = UdpDriver('127.0.0.1', d_.port, batch=5, sensor_timeout_s=0.05, connect_timeout_s=2.0)
    try:
        d.open()
        d.start()
        epoch0 = d.epoch_mono_ns
        host = _Host(d, 5, 3)
        readings = host.run(400)
        moved = d.epoch_mono_ns - epoch0
    finally:
        d.close()
        d_.stop()
    n = len(readings)
    drift = -ppm * 1e-6 * n * DT_NS  # the device's sample n comes this much later
    print({'ppm': ppm, 'epoch_moved_ms': moved * 1e-6, 'expected_ms': drift * 1e-6,
           'max_pending': host.max_pending, 'full_waits': host.full_waits, 'samples': n})
    assert abs(moved - drift) < 0.5 * DT_NS, (moved, drift)
    # no backlog builds up: as many frames held back at the end as at the start
    held = host.pending
    assert sum(held[-100:]) / 100 - sum(held[:100]) / 100 < 2.0, (held[:100], held[-100:])
    assert [r.k for r in readings] == list(range(n))


@pytest.mark.realtime
def test_udp_driver_device_restart_realigns():
    """The device dies and another starts on its port (a new boot, numbering from 0): the
    driver raises while it is gone, then places the new frames at the host sample of their
    arrival (the outage left out) with the message phase kept; horizons land again."""
    import time

    first = _Device()
    port = first.port
    d = UdpDriver('127.0.0.1', port, batch=5, sensor_timeout_s=0.03, connect_timeout_s=2.0)
    host = _Host(d, 5, 3)
    second = None
    try:
        d.open()
        host.run(60)
        k_before, k0_before = host.readings[-1].k, d.k0
        first.stop()
        host.run(30, on_error=d.safe)  # 150 ms without a device
        assert host.errors > 0
        second = _Device(5, 3, port)
        k_up = (time.monotonic_ns() - d.epoch_mono_ns) // DT_NS  # the host's sample now
        n = len(host.readings)
        host.run(40, on_error=d.safe)
        after = host.readings[n:]
        assert after and d.restarts == 1 and d.k0 != k0_before and d.k0 % 5 == 0
        assert after[0].k - k_before - 1 >= 0.8 * 150, 'the outage is left out'
        # the first new frame at the host sample of its arrival (soon after the driver's next
        # frame told the new device where to send)
        assert k_up <= after[0].k <= k_up + 60, (k_up, after[0].k)
        # safe() reached the new device (idle only for the samples decided before it did)
        sources = [r.source for r in after]
        assert set(sources) <= {IDLE, SAFE} and sources[-1] == SAFE, sources
        d.enable()
        m = len(host.readings)
        host.run(60)
        again = host.readings[m:]
    finally:
        d.close()
        if second is not None:
            second.stop()
    ks = [r.k for r in host.readings]
    assert ks == sorted(set(ks)), 'host samples in order, none twice'
    _check_applied(again)
    assert any(r.source == FRESH for r in again), [r.source for r in again][:40]
