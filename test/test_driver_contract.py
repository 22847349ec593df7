"""Pure tests of the driver contract (no ROS): the wire format, the safety layer's rules, the
sim driver against the plant, the UDP driver against the emulator on loopback."""

from __future__ import annotations

import math
import threading

import pytest

from eha_control import params
from eha_sim.config import plant_config
from eha_sim.device import wire
from eha_sim.driver import Differentiator, Driver, DriverError, SimDriver
from eha_sim.horizon import Horizon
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


def test_udp_driver_against_emulator_on_loopback():
    from eha_sim.device.emulator import Emulator

    values = params.load_params(None)['eha_sim']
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
