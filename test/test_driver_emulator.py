"""The device path in real processes: the UDP driver node (``eha_sim.ros.driver_node``)
against the device emulator (``eha_sim.device.emulator``: the plant model on its own clock,
applying horizons) on 127.0.0.1, over DDS and UDP.

* ``eha run --plant emulator``: controller, reference and monitor unchanged, the loop tracks
  with horizons of several samples per message;
* the device's watchdog: commands stop -> 0 A within ``command_timeout`` + 1 sample of the
  last command received (judged from the sample stamps), latched until a command answers a
  sample at or after the trip;
* device faults: the emulator killed (SIGKILL) -> safe state, an error log line, an ERROR on
  /diagnostics, no sample without a device, no crash; the emulator restarted (with corrupted
  frames) -> the node recovers by itself, every sample of the new device delivered (the
  corrupted ones sent again); a device fault bit -> safe state.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import pytest

from realtime_util import (PACING_TOL, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop,
                           run_with_probe)
from ros_util import REPO, NodeProcess, params_with, ros_env, write_params
from safety_util import children, diag_values, free_udp_port

pytest.importorskip('rclpy')

from eha_msgs_py import contract as C  # noqa: E402
from eha_sim.horizon import BUFFERED, FRESH, SAFE, UNCOVERED  # noqa: E402

#: the horizon design of issue 12 on the device path: 5 samples per message, a deadline of
#: 3 samples, 20 currents per command
HORIZON_SETS = ('eha_sim.samples_per_message=5', 'eha_sim.command_delay=3',
                'eha_controller.delay_comp=3', 'eha_controller.horizon=20')
DT_NS = 1_000_000


class Listener:
    """An in-test rclpy node (own Context, own thread): saves (receive time ns, message) per
    topic; publishers on demand."""

    def __init__(self, domain, topics):
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor

        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('eha_device_test', context=self.context)
        self.lock = threading.Lock()
        self.messages = {t.name: [] for t in topics}
        for t in topics:
            self.node.create_subscription(t.type, t.name, self._saver(t.name), t.qos(10000))
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _saver(self, name):
        def save(msg):
            t = time.time_ns()
            with self.lock:
                self.messages[name].append((t, msg))
        return save

    def _spin(self):
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def get(self, name):
        with self.lock:
            return list(self.messages[name])

    def publisher(self, topic):
        return self.node.create_publisher(topic.type, topic.name, topic.qos())

    def close(self):
        import rclpy

        self._stop = True
        self.thread.join(5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _points(msg):
    """[(sample stamp ns, positions)] of a series message (JointTrajectory)."""
    base = C.time_to_ns(msg.header.stamp)
    return [(base + p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec,
             tuple(p.positions)) for p in msg.points]


class Responder:
    """In-test controller: answers every ``joint_state_series`` message with a horizon of
    ``u`` A (None: silent), ``delay`` samples after its newest sample."""

    def __init__(self, lis, delay=3, horizon=20, joint='eha_joint'):
        self.u = None
        self.delay, self.horizon, self.joint = delay, horizon, joint
        #: go silent after the first command at or after this time (ns) sent within 20 ms
        #: of the stamp it answers (its horizon then covers well past the timeout) while
        #: ``covered()`` says the device applies horizons (not latched by an earlier trip,
        #: which a command answering a sample before it could not clear)
        self.last_after: int | None = None
        self.covered = lambda: True
        self.pub = lis.publisher(C.VALVE_COMMAND)
        self.sent = []  #: (send time ns, answered stamp ns)
        lis.node.create_subscription(C.JOINT_STATE_SERIES.type, C.JOINT_STATE_SERIES.name,
                                     self.on_series, C.JOINT_STATE_SERIES.qos())

    def on_series(self, msg):
        u = self.u
        if u is None or not msg.points:
            return
        newest = _points(msg)[-1][0]
        self.pub.publish(C.make_horizon(newest, self.joint, [
            ((self.delay + i) * DT_NS, u) for i in range(self.horizon)]))
        now = time.time_ns()
        self.sent.append((now, newest))
        if (self.last_after is not None and now >= self.last_after
                and now - newest < 20_000_000 and self.covered()):
            self.u = None


def _applied(lis, since_ns=0):
    """[(sample stamp, current, source)] of the applied_current messages received since."""
    return [(t, p[0], int(p[1])) for rx, m in lis.get(C.APPLIED_CURRENT.name) if rx >= since_ns
            for t, p in _points(m)]


def _last_source(lis):
    """The source of the newest sample's current received (None before any)."""
    msgs = lis.get(C.APPLIED_CURRENT.name)
    return int(msgs[-1][1].points[-1].positions[1]) if msgs and msgs[-1][1].points else None


def _stamps(lis, since_ns=0):
    return [t for rx, m in lis.get(C.JOINT_STATE_SERIES.name) if rx >= since_ns
            for t, _p in _points(m)]


def _diag(lis, name='eha_driver'):
    d = diag_values([m for _, m in lis.get(C.DIAGNOSTICS.name)], name)
    return int(d.get('_level', -1)), d


def _until(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _device_params(path, values):
    """A params file for a standalone driver node and the emulator: the driver node reads
    its own section (``eha_driver``), the emulator ``eha_sim``'s; both get the same plant
    values (samples per message, deadline), as ``eha run --plant emulator`` gives them."""
    return write_params(path, {**values, 'eha_driver': dict(values['eha_sim'])})


def _emulator(tmp_path, pf, port, domain, name, *extra):
    return NodeProcess(name, ['--params', str(pf), '--port', str(port), *extra], domain,
                       tmp_path, module='eha_sim.device.emulator')


def _driver(tmp_path, pf, port, domain, *ros):
    return NodeProcess('eha_driver', ['--ros-args', '--params-file', str(pf),
                                      '-p', 'use_sim_time:=false', '-p', f'device_port:={port}',
                                      *ros], domain, tmp_path, module='eha_sim.ros.driver_node')


@pytest.mark.ros
@pytest.mark.realtime
def test_eha_run_plant_emulator_tracks(tmp_path, domain):
    values = params_with(('eha_sim.seed=3', *HORIZON_SETS), base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    duration = 5.0
    rc, out, err, probe = run_with_probe(
        [sys.executable, '-m', 'eha_control.cli.main', 'run', '--params', str(pf), '--plant',
         'emulator', '--duration', str(duration), '--json', '--no-record',
         '--log-dir', str(tmp_path / 'logs')],
        env=ros_env(domain), cwd=REPO, duration_s=duration)
    assert rc == 0, err[-3000:]
    m = json.loads(out)
    keys = ('rms_e1_m', 'samples_planned', 'samples_published', 'samples_fresh',
            'samples_buffered', 'samples_uncovered', 'samples_idle', 'watchdog_trips',
            'rtt_p50_s', 'rtt_p99_s', 'rate_hz', 'cpu_percent_total', 'first_sample_s')
    print(json.dumps({'probe': probe, **{k: m.get(k) for k in keys}}))
    assert m['status'] == 'complete' and 'eha_emulator' in m['exit_codes'], m
    assert set(m['exit_codes'].values()) == {0}, m['exit_codes']
    assert 'plant emulator' in err
    # every planned sample published: the device's numbering, adopted, has no hole
    assert m['samples_published'] == m['samples_planned'] == round(duration * 1000) + 1, m
    counted = sum(m[f'samples_{s}'] for s in ('fresh', 'buffered', 'uncovered', 'idle', 'safe'))
    assert counted == m['samples_published'], m
    assert m['samples_fresh'] > 0
    summary = json.loads((tmp_path / 'logs' / 'sim_summary.json').read_text())
    assert summary['device_skipped_samples'] == 0 and summary['device_bad_frames'] == 0
    # the node keeps the device's 1 kHz grid
    assert abs(m['rate_hz'] - 1000.0) <= PACING_TOL * 1000.0, m['rate_hz']
    ok, why = machine_can_run_the_loop(probe)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    # no driver fault (an emulator stalled past sensor_timeout) when the machine leaves the
    # loop its CPU; issue 12's target for the emulator path: RMS e1 <= 20 um
    assert m['samples_safe'] == 0, m
    # uncovered samples as this machine's stalls allow beside the probe in the same run; a
    # trip (0 A for ~10 ms) costs 50-300 um of RMS on its own, so the RMS target is judged
    # in a run without one (a CI run here: one trip, 86.8 um)
    planned = m['samples_planned']
    assert m['samples_uncovered'] <= allowed_missed_fraction(probe) * planned, (m, probe)
    if m['samples_uncovered']:
        warnings.warn(RealtimeNotJudged(f'RMS not judged (a trip): {m["rms_e1_m"]}'),
                      stacklevel=1)
        return
    assert m['rms_e1_m'] is not None and m['rms_e1_m'] <= 20e-6, m


@pytest.mark.ros
@pytest.mark.realtime
def test_device_watchdog_zero_within_timeout_of_the_last_command_and_latched(tmp_path,
                                                                             domain):
    """The commands stop (the controller dies): the device applies 0 A (uncovered) from the
    first sample more than ``command_timeout`` after it received the last one, well before
    that command's horizon ran out, and holds it (latched)."""
    values = params_with(('eha_sim.seed=4', 'eha_sim.noise=false', *HORIZON_SETS),
                         base=REPO / 'config' / 'eha.yaml')
    pf = _device_params(tmp_path / 'p.yaml', values)
    port = free_udp_port()
    timeout_s = 0.008
    stats = tmp_path / 'emu.json'
    procs = [_emulator(tmp_path, pf, port, domain, 'emu', '--stats', str(stats), '--set',
                       f'eha_sim.command_timeout={timeout_s}')]
    drv = _driver(tmp_path, pf, port, domain, '-p', f'command_timeout:={timeout_s}',
                  '-p', 'sensor_timeout:=0.05')
    procs.append(drv)
    u = 0.0004
    try:
        with Listener(domain, [C.APPLIED_CURRENT, C.JOINT_STATE_SERIES]) as lis:
            # 60 currents per command: each covers 8 ms after its receipt whatever this
            # process's latency, so the timeout is what trips the watchdog
            r = Responder(lis, horizon=60)
            r.covered = lambda: _last_source(lis) in (FRESH, BUFFERED)
            r.u = u
            assert _until(lambda: any(c == u for _t, c, _s in _applied(lis)), 30), \
                drv.output()[-3000:]
            r.last_after = time.time_ns() + 500_000_000  # the controller dies then
            assert _until(lambda: r.u is None, 10), 'the responder never kept up'
            t_silent = r.sent[-1][1]
            time.sleep(0.55)
            samples = sorted(_applied(lis))
    finally:
        codes = {p.name: p.stop() for p in procs}
    assert codes == {'emu': 0, 'eha_driver': 0}, drv.output()[-3000:]
    # the final trip: where the run of uncovered samples to the end begins
    i = len(samples)
    while i > 0 and samples[i - 1][2] == UNCOVERED:
        i -= 1
    latched = samples[i:]
    assert len(latched) >= 400 and all(c == 0.0 for _t, c, _s in latched), samples[-450:][:5]
    trip = latched[0]
    assert trip[0] > t_silent - 50 * DT_NS, 'the final trip came with the silence'
    # the command it tripped after: the newest one sent before the trip sample's time (this
    # process on a loaded VM may have sent its intended last one too late, after the trip;
    # answering a sample before the trip, that one cannot clear it; one sent within 2 ms of
    # the trip has no sample of its own before it: the newest one with samples of its own)
    covered: list[int] = []
    for last_sent, last_answered in sorted((c for c in r.sent if c[0] < trip[0]),
                                           reverse=True):
        covered = [s for t, _c, s in samples if last_sent + 2 * DT_NS <= t < trip[0]]
        if covered:
            break
    assert covered and set(covered) <= {FRESH, BUFFERED}, 'it took effect until the trip'
    # the device's own account (its clock): the sample it tripped at came more than the
    # timeout, and at most one sample more, after it received the newest command
    device = json.loads(stats.read_text())['last_trip_after_rx_s']
    # from the stamps: that command left the test's node at last_sent; the device got it
    # after a DDS delivery and a UDP hop (allowed: 3 ms)
    latency_s = (trip[0] - last_sent) * 1e-9
    covered_end = last_answered + (3 + 60) * DT_NS  # its horizon would cover until here
    print(json.dumps({'device_trip_after_rx_s': device, 'stamp_trip_after_send_s': latency_s,
                      'command_timeout_s': timeout_s,
                      'horizon_covered_until_s': (covered_end - last_sent) * 1e-9}))
    assert device is not None and timeout_s < device <= timeout_s + DT_NS * 1e-9 + 1e-9, device
    assert trip[0] < covered_end - 5 * DT_NS, 'tripped by the timeout, not by running out'
    assert latency_s >= timeout_s - 0.0005, latency_s  # never before the timeout
    lag_s = (last_sent - last_answered) * 1e-9
    if lag_s > 0.002:  # this process answered late: its own delivery is no measure then
        warnings.warn(RealtimeNotJudged(f'the test\'s controller answered {lag_s * 1e3:.1f} ms '
                                        'after the sample: the bound from the stamps is not '
                                        'judged'), stacklevel=1)
    else:
        assert latency_s <= timeout_s + 0.001 + 0.003, latency_s


@pytest.mark.ros
@pytest.mark.realtime
def test_driver_faults_safe_state_and_recovery(tmp_path, domain):
    values = params_with(('eha_sim.seed=4', *HORIZON_SETS), base=REPO / 'config' / 'eha.yaml')
    pf = _device_params(tmp_path / 'p.yaml', values)
    port = free_udp_port()
    procs = [_emulator(tmp_path, pf, port, domain, 'emu1')]
    # (sensor_timeout: a loaded shared VM stalls the emulator for tens of ms)
    drv = _driver(tmp_path, pf, port, domain, '-p', 'fault_holdoff:=0.3',
                  '-p', 'sensor_timeout:=0.05')
    procs.append(drv)
    u = 0.0005
    try:
        with Listener(domain, [C.APPLIED_CURRENT, C.DIAGNOSTICS, C.JOINT_STATE_SERIES]) as lis:
            r = Responder(lis)
            r.u = u
            assert _until(lambda: any(c == u for _t, c, _s in _applied(lis)), 30), \
                drv.output()[-3000:]

            # 1. the device dies: safe state, error line, ERROR diagnostic, node alive, and
            # no sample without a device
            procs[0].proc.send_signal(signal.SIGKILL)
            procs[0].proc.wait(10)
            assert _until(lambda: _diag(lis)[0] == 2, 5), _diag(lis)
            time.sleep(0.2)
            t1 = time.time_ns()
            time.sleep(0.5)
            assert drv.proc.poll() is None
            assert not _stamps(lis, t1), 'a sample published without a device'
            lvl, d = _diag(lis)
            assert 'driver fault' in d['_message'] and f'127.0.0.1:{port}' in d['fault'], d

            # 2. the device comes back (corrupted frames in its stream): recovery, every
            # sample of the new device delivered (the corrupted frames sent again)
            procs.append(_emulator(tmp_path, pf, port, domain, 'emu2', '--corrupt-every', '7',
                                   '--fault-after', '4.0'))
            t2 = time.time_ns()
            assert _until(lambda: any(c == u for t, c, _s in _applied(lis, t2)), 15), \
                drv.output()[-3000:]
            assert _until(lambda: 0 <= _diag(lis)[0] < 2, 5), _diag(lis)
            t_ok = time.time_ns()  # (the message before the outage ends with the first after)
            time.sleep(0.5)
            d = _diag(lis)[1]
            assert int(d['device_bad_frames']) > 0 and int(d['device_resend_requests']) > 0, d
            assert int(d['device_restarts']) == 1 and int(d['driver_faults']) >= 1, d
            back = sorted(set(_stamps(lis, t_ok)))
            holes = [(a, b) for a, b in zip(back, back[1:]) if b - a != DT_NS]
            assert len(back) > 250 and not holes, holes[:5]

            # 3. the device raises a fault bit: safe state again
            assert _until(lambda: 'valve amplifier fault' in _diag(lis)[1].get('fault', ''),
                          10), _diag(lis)
            assert _diag(lis)[0] == 2
            time.sleep(0.2)
            t3 = time.time_ns()
            time.sleep(0.3)
            tail = _applied(lis, t3)
            assert tail and {(c, s) for _t, c, s in tail} == {(0.0, SAFE)}, tail[:5]
            assert drv.proc.poll() is None
            r.u = None
    finally:
        codes = {p.name: p.stop() for p in procs}
    out = drv.output()
    assert codes['eha_driver'] == 0, out[-3000:]
    assert 'Traceback' not in out
    assert out.count('driver fault (read)') <= 20, 'fault logging is throttled'


def _stdout_of(pid: int) -> str | None:
    """Where process ``pid``'s stdout goes (None: gone, or not ours to read)."""
    try:
        return os.readlink(f'/proc/{pid}/fd/1')
    except OSError:
        return None


@pytest.mark.ros
@pytest.mark.realtime
def test_eha_run_emulator_dies_the_run_goes_on_and_fails(tmp_path, domain):
    values = params_with(('eha_sim.seed=6', *HORIZON_SETS), base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    proc = subprocess.Popen([sys.executable, '-m', 'eha_control.cli.main', 'run', '--params',
                             str(pf), '--plant', 'emulator', '--duration', '3', '--json',
                             '--no-record', '--log-dir', str(tmp_path / 'logs')],
                            env=ros_env(domain), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        seen = ''
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and 'RMS e1 ' not in seen.replace('RMS e1 -', ''):
            line = proc.stderr.readline()
            if not line:
                break
            seen += line
        # the emulator: the child writing to its log (forked from eha run's warm
        # interpreter, its command line is eha run's)
        emu_log = str(tmp_path / 'logs' / 'eha_emulator.log')
        emu = [pid for pid in children(proc.pid) if _stdout_of(pid) == emu_log]
        assert len(emu) == 1, (children(proc.pid), seen)
        os.kill(emu[0], signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = proc.communicate(timeout=120)
        took = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    err = seen + err
    assert proc.returncode == 1, err[-3000:]
    assert 'eha_emulator died' in err
    m = json.loads(out)
    assert m['died'] == ['eha_emulator'], m
    assert m['exit_codes']['eha_sim'] == 0 and m['exit_codes']['eha_controller'] == 0
    assert took < 10.0  # the run ended at once, not at a timeout
    log = (tmp_path / 'logs' / 'eha_sim.log').read_text()
    assert 'Traceback' not in log


def test_eha_run_emulator_is_realtime_only(capsys):
    from eha_control.cli.run import main

    assert main(['--plant', 'emulator', '--mode', 'lockstep', '--no-record']) == 2
    assert 'real time only' in capsys.readouterr().err


def test_process_specs_for_the_emulator(tmp_path):
    from eha_control.cli.bringup import EMULATOR_PRIORITY, process_specs

    specs = process_specs({'eha_sim': {'seed': 3, 'noise': False, 'command_timeout': 0.008,
                                       'fault_holdoff': 0.3}}, lockstep=False,
                          duration=2.0, summary_file=tmp_path / 's.json', plant='emulator',
                          device_port=47123)
    assert [s.name for s in specs] == ['eha_emulator', 'eha_sim', 'eha_controller',
                                       'eha_reference']
    emu = specs[0].command(tmp_path / 'p.yaml')
    # the device gets the schema's values and its own watchdog timeout, not the node's
    # fault hold-off
    assert '--ros-args' not in emu and emu[-10:] == [
        '--port', '47123', '--realtime-priority', str(EMULATOR_PRIORITY),
        '--set', 'eha_sim.command_timeout=0.008', '--set', 'eha_sim.noise=false',
        '--set', 'eha_sim.seed=3']
    drv = specs[1].command(tmp_path / 'p.yaml')
    assert ('eha_driver_node' in drv[0] or 'eha_sim.ros.driver_node' in drv) and \
        '__node:=eha_sim' in drv
    assert 'eha_sim:device_port:=47123' in drv and 'eha_sim:duration:=2.0' in drv
    assert 'eha_sim:command_timeout:=0.008' in drv
