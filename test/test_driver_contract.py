"""Pure tests of the driver contract (no ROS): the wire format, the safety layer's rules, the
sim driver against the plant, the UDP driver against the emulator on loopback."""

from __future__ import annotations

import math
import threading

import pytest

from eha_control import params as P
from eha_sim.config import plant_config
from eha_sim.device import wire
from eha_sim.driver import Differentiator, Driver, DriverError, SimDriver
from eha_sim.plant import Plant
from eha_sim.safety import SafetyConfig, SafetyLayer
from eha_sim.device.udp_driver import UdpDriver


def test_wire_round_trip_and_rejection():
    f = wire.pack_command(7, 123_000_000, -0.0125, True)
    assert len(f) == wire.COMMAND_SIZE == 32
    c = wire.unpack_command(f)
    assert (c.seq, c.stamp_ns, c.current, c.enable) == (7, 123_000_000, -0.0125, True)
    s = wire.pack_sensor(9, 42, (0.01, -0.2, 3.0e6), 0.02, 4, (1.0, 2.0, 3.0, 4.0, 5.0))
    assert len(s) == wire.SENSOR_SIZE == 100
    r = wire.unpack_sensor(s)
    assert (r.seq, r.k, r.x1, r.x2, r.x3, r.applied) == (9, 42, 0.01, -0.2, 3.0e6, 0.02)
    assert wire.fault_names(r.faults) == ('valve amplifier fault',)
    assert r.truth == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert wire.unpack_sensor(wire.pack_sensor(1, 1, (0.0, 0.0, 0.0), 0.0)).truth is None
    bad = [s[:-1] + bytes([s[-1] ^ 1]), s[:-1], s + b'\0', b'EHAC' + s[4:], f]
    for b in bad:
        with pytest.raises(wire.FrameError):
            wire.unpack_sensor(b)
    with pytest.raises(wire.FrameError):
        wire.unpack_command(wire.pack_command(1, 0, math.nan))


def _layer(**kw):
    return SafetyLayer(SafetyConfig(**kw))


def test_safety_layer_rules():
    ms = 1_000_000
    s = _layer()
    assert s.apply(0.01, 0.0, 0.0, 0) == 0.0 and s.state() == 'waiting for commands'
    s.command_received(0)
    assert s.apply(0.01, 0.0, 0.0, 1 * ms) == 0.01
    assert s.apply(1.0, 0.0, 0.0, 2 * ms) == 0.05 and s.counters.saturated == 1
    assert s.apply(-1.0, 0.0, 0.0, 3 * ms) == -0.05
    # watchdog: > 5 ms since the last receipt -> 0 A, latched until a command arrives
    assert s.apply(0.01, 0.0, 0.0, 5 * ms) == 0.01
    assert s.apply(0.01, 0.0, 0.0, 5 * ms + 1) == 0.0 and s.tripped
    assert s.last_trip_latency_s == pytest.approx(0.005, abs=1e-6)
    assert s.apply(0.01, 0.0, 0.0, 6 * ms) == 0.0 and s.counters.watchdog_trips == 1
    assert s.command_received(7 * ms) is True
    assert s.apply(0.01, 0.0, 0.0, 7 * ms) == 0.01
    # position soft limits: refuse driving further out, pass driving back
    assert s.apply(0.01, 0.046, 0.0, 7 * ms) == 0.0
    assert s.apply(-0.01, 0.046, 0.0, 7 * ms) == -0.01
    assert s.apply(-0.01, -0.05, 0.0, 7 * ms) == 0.0
    assert s.counters.position_limited == 2
    # velocity limit: refuse a current in the direction of motion
    assert s.apply(0.01, 0.0, 0.6, 7 * ms) == 0.0
    assert s.apply(-0.01, 0.0, 0.6, 7 * ms) == -0.01
    # e-stop latched until reset, reset refused while asserted
    assert s.estop(True) is True
    assert s.apply(0.01, 0.0, 0.0, 7 * ms) == 0.0
    assert s.reset_estop()[0] is False
    s.estop(False)
    assert s.apply(0.01, 0.0, 0.0, 7 * ms) == 0.0
    assert s.reset_estop()[0] is True
    assert s.apply(0.01, 0.0, 0.0, 7 * ms) == 0.01
    # fault: 0 A, cleared only after the hold-off
    s.fault('read: gone', 8 * ms)
    assert s.apply(0.01, 0.0, 0.0, 8 * ms) == 0.0 and s.state() == 'fault'
    assert not s.clear_fault(9 * ms)
    assert s.clear_fault(8 * ms + 500 * ms)
    s.command_received(508 * ms)
    assert s.apply(0.01, 0.0, 0.0, 508 * ms) == 0.01
    s.reject('malformed')
    s.reject('malformed')
    assert s.status()['rejected_total'] == 2


def test_watchdog_trip_cleared_only_by_a_command_after_it():
    """A command the controller sent before the trip, taken from the queue after it (a dead
    controller's last messages, or the plant process's own stall), does not clear the trip;
    one answering the trip's sample or a later one does."""
    ms = 1_000_000
    s = _layer()
    assert s.command_received(0, 100 * ms) is False  # armed
    assert s.apply(0.01, 0.0, 0.0, 1 * ms, 101 * ms) == 0.01
    assert s.apply(0.01, 0.0, 0.0, 7 * ms, 107 * ms) == 0.0 and s.tripped
    assert s.trip_sample_ns == 107 * ms
    for late in (101, 104, 106):  # queued before the trip, taken after it
        assert s.command_received(8 * ms, late * ms) is False
    assert s.tripped and s.counters.stale_after_trip == 3
    assert s.status()['last_trip_sample_ns'] == 107 * ms
    assert s.status()['last_command_sample_ns'] == 100 * ms  # the stale ones are not taken
    assert s.apply(0.01, 0.0, 0.0, 8 * ms, 108 * ms) == 0.0
    assert s.counters.watchdog_trips == 1 and s.last_rx_ns == 0  # still the same trip
    assert s.command_received(9 * ms, 107 * ms) is True  # answers the trip's sample
    assert not s.tripped and s.last_rx_ns == 9 * ms and s.last_sample_ns == 107 * ms
    assert s.apply(0.01, 0.0, 0.0, 9 * ms, 109 * ms) == 0.01
    # not tripped: any valid command feeds the watchdog (order is the node's business)
    assert s.command_received(10 * ms, 105 * ms) is False and s.last_rx_ns == 10 * ms
    assert s.status()['stale_after_trip'] == 3


def test_safe_hold_current_and_lockstep_without_watchdog():
    s = _layer(safe_current=-0.002)
    s.command_received(0)
    assert s.apply(0.01, 0.0, 0.0, 10_000_000) == -0.002
    s = _layer(watchdog=False)
    assert s.apply(0.01, 0.0, 0.0, 10**12) == 0.01


def test_sim_driver_is_the_plant():
    cfg = plant_config(P.load_params(None)['eha_sim'])
    d = SimDriver(cfg)
    assert isinstance(d, Driver)
    p = Plant(cfg)
    for k in range(50):
        y = p.measure()
        r = d.read()
        assert (r.x1, r.x2, r.x3) == y and r.truth[:3] == p.x
        u = 0.01 * math.sin(k / 5)
        p.advance(u)
        d.write(u)


def test_differentiator():
    dv = Differentiator(1000.0, cutoff_hz=200.0)
    for k in range(200):
        v = dv(0.1 * k / 1000.0)
    assert v == pytest.approx(0.1, rel=1e-6)


def test_udp_driver_against_emulator_on_loopback():
    from eha_sim.device.emulator import Emulator

    values = P.load_params(None)['eha_sim']
    emu = Emulator(values, '127.0.0.1', 0)
    port = emu.sock.getsockname()[1]
    stop: list[int] = []
    th = threading.Thread(target=emu.run, args=(5.0, 0.0, 5, 0.0, stop), daemon=True)
    th.start()
    d = UdpDriver('127.0.0.1', port, sensor_timeout_s=0.05, connect_timeout_s=2.0)
    try:
        assert isinstance(d, Driver)
        d.open()
        import time

        for _ in range(200):
            r = d.read()
            d.write(0.01)
            time.sleep(0.001)
        assert r.truth is not None and math.isfinite(r.x1)
        assert emu.current == pytest.approx(0.01)
        assert d.bad_frames > 0  # every 5th frame corrupted: dropped, counted
        stop.append(1)
        th.join(2.0)
        d.read()  # the frames still in the socket
        time.sleep(0.1)
        with pytest.raises(DriverError, match='no valid sensor frame'):
            d.read()
    finally:
        stop.append(1)
        d.close()
        emu.sock.close()
