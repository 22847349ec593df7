"""The swap: the UDP driver node (``eha_sim.ros.driver_node``) against the device emulator
(``eha_sim.device.emulator``, the plant model in real time on 127.0.0.1) in real processes.

* ``eha run --plant emulator``: controller, reference and monitor unchanged, the loop tracks;
* device faults: the emulator killed (SIGKILL) -> safe state (0 A), an error log line, an
  ERROR on /diagnostics, no crash; the emulator restarted -> the node recovers by itself;
  a device fault bit -> safe state; corrupted frames are dropped and counted.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import warnings

import pytest

from realtime_util import (PACING_TOL, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop, run_with_probe)
from safety_util import (REPO, STABLE_SETS, Listener, Proc, Responder, diag_values, env,
                         free_udp_port, params_with, write_params)

pytest.importorskip('rclpy')

from eha_msgs_py import contract as C  # noqa: E402

DURATION = 3.0


@pytest.mark.ros
@pytest.mark.realtime
def test_eha_run_plant_emulator_tracks(tmp_path):
    # the default design (config/eha.yaml): the emulator's two unsynchronised clocks add a
    # sample of delay, which it takes in its stride (offline, 2 samples: 8 um RMS on this step)
    values = params_with(('eha_sim.seed=3', 'eha_reference.profile=step'),
                         base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    rc, out, err, probe = run_with_probe(
        [sys.executable, '-m', 'eha_control.cli.main', 'run', '--params', str(pf), '--plant',
         'emulator', '--duration', str(DURATION), '--json', '--no-record'],
        env=env(54), cwd=REPO, duration_s=DURATION)
    assert rc == 0, err[-3000:]
    m = json.loads(out)
    print(json.dumps({'probe': probe, **{k: m[k] for k in (
        'rate_hz', 'sim_samples', 'missed_samples', 'lost_commands', 'rtt_p50_s', 'rtt_p99_s',
        'rms_e1_m', 'cpu_percent')}}))
    assert m['status'] == 'complete' and 'eha_emulator' in m['exit_codes']
    assert 'plant emulator' in err
    # the driver node keeps the 1 kHz grid (planned samples over its wall time), whatever
    # the machine does; what it misses is judged against the probe (realtime_util; before:
    # 900 < rate_hz < 1100 whatever the load)
    rate = values['eha_sim']['rate_hz']
    planned = m['sim_samples'] + m['missed_samples']
    pacing = (planned - 1) * m['rate_hz'] / (m['sim_samples'] - 1)
    assert abs(pacing - rate) <= PACING_TOL * rate, (pacing, m)
    assert m['rms_e1_m'] is not None
    ok, why = machine_can_run_the_loop(probe)
    if not ok:
        warnings.warn(RealtimeNotJudged(why), stacklevel=1)
        return
    assert m['missed_samples'] <= allowed_missed_fraction(probe) * planned, (m, probe)
    assert m['samples'] > 0.8 * m['sim_samples']
    # a 10 mm step: standing still would be ~9 mm RMS (loose: lost commands and watchdog
    # trips on this shared CPU)
    assert m['rms_e1_m'] < 2e-3, m


def _emulator(tmp_path, pf, port, name, *extra):
    return Proc(name, [sys.executable, '-m', 'eha_sim.device.emulator', '--params', str(pf),
                       '--port', str(port), *extra], 55, tmp_path)


def _level(lis):
    d = diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_driver')
    return int(d.get('_level', -1)), d


def _applied_since(lis, t_ns):
    return [m.effort[0] for t, m in lis.get(C.APPLIED_CURRENT.name) if t >= t_ns]


def _states_since(lis, t_ns):
    return [m for t, m in lis.get(C.JOINT_STATES.name) if t >= t_ns]


def _until(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.ros
@pytest.mark.realtime
def test_driver_faults_safe_state_and_recovery(tmp_path):
    values = params_with(STABLE_SETS + ('eha_sim.seed=4',))
    pf = write_params(tmp_path / 'p.yaml', values)
    port = free_udp_port()
    procs = [_emulator(tmp_path, pf, port, 'emu1')]
    drv = Proc.node('eha_driver', 'eha_sim.ros.driver_node', pf, 55, tmp_path,
                    '-p', f'device_port:={port}', '-p', 'fault_holdoff:=0.3',
                    '-p', 'sensor_timeout:=0.05')  # (a loaded shared VM stalls the emulator)
    procs.append(drv)
    u = 0.0005
    try:
        with Listener(55, [C.APPLIED_CURRENT, C.DIAGNOSTICS, C.JOINT_STATES]) as lis:
            r = Responder(lis)
            r.u = u
            assert _until(lambda: u in _applied_since(lis, 0), 30), drv.output()[-3000:]

            # 1. the device dies: safe state, error line, ERROR diagnostic, node alive
            procs[0].kill()
            t_kill = time.time_ns()
            assert _until(lambda: _level(lis)[0] == 2, 5), _level(lis)
            time.sleep(0.3)
            t1 = time.time_ns()
            time.sleep(0.5)
            assert drv.alive()
            a = _applied_since(lis, t1)
            assert a and set(a) == {0.0}, 'safe state: 0 A while the device is gone'
            assert not _states_since(lis, t1), 'no joint_states without a valid reading'
            zero_after = min(t for t, m in lis.get(C.APPLIED_CURRENT.name)
                             if t > t_kill and m.effort[0] == 0.0)
            lvl, d = _level(lis)
            assert 'driver fault' in d['_message'] and f'127.0.0.1:{port}' in d['fault'], d

            # 2. the device comes back (with corrupted frames in the stream): recovery
            procs.append(_emulator(tmp_path, pf, port, 'emu2', '--corrupt-every', '7',
                                   '--fault-after', '4.0'))
            t2 = time.time_ns()
            assert _until(lambda: u in _applied_since(lis, t2), 15), drv.output()[-3000:]
            assert _states_since(lis, t2)
            assert _until(lambda: 0 <= _level(lis)[0] < 2, 5), _level(lis)  # (WARN: lost cmds)
            d = _level(lis)[1]
            assert int(d['device_bad_frames']) > 0  # dropped and counted
            assert int(d['driver_faults']) >= 1

            # 3. the device raises a fault bit: safe state again
            assert _until(lambda: 'valve amplifier fault' in _level(lis)[1].get('fault', ''),
                          10), _level(lis)
            assert _level(lis)[0] == 2
            time.sleep(0.2)
            t3 = time.time_ns()
            time.sleep(0.3)
            assert set(_applied_since(lis, t3)) == {0.0}
            assert drv.alive()
            r.u = None
    finally:
        codes = {p.name: p.stop() for p in procs}
    out = drv.output()
    assert codes['eha_driver'] == 0, out[-3000:]
    assert 'Traceback' not in out
    assert out.count('driver fault (read)') <= 20, 'fault logging is throttled'
    print(json.dumps({'fault_to_zero_current_s': (zero_after - t_kill) * 1e-9}))


@pytest.mark.ros
@pytest.mark.realtime
def test_eha_run_emulator_dies_the_run_goes_on_and_fails(tmp_path):
    values = params_with(STABLE_SETS + ('eha_sim.seed=6',))
    pf = write_params(tmp_path / 'p.yaml', values)
    proc = subprocess.Popen([sys.executable, '-m', 'eha_control.cli.main', 'run', '--params', str(pf),
                             '--plant', 'emulator', '--duration', '3', '--json', '--no-record',
                             '--log-dir', str(tmp_path / 'logs')],
                            env=env(60), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    from safety_util import children

    try:
        seen = ''
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and 'RMS e1 ' not in seen.replace('RMS e1 -', ''):
            line = proc.stderr.readline()
            if not line:
                break
            seen += line
        emu = [pid for pid, c in children(proc.pid).items()
               if any(w.endswith(('eha_emulator', 'eha_sim.device.emulator')) for w in c.split()[:3])]
        assert len(emu) == 1, (children(proc.pid), seen)
        import os
        import signal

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
    assert took < 10.0  # the run ended at its planned end, not at a timeout
    log = (tmp_path / 'logs' / 'eha_sim.log').read_text()
    assert 'driver fault' in log and 'Traceback' not in log


def test_eha_run_emulator_is_realtime_only(capsys):
    from eha_control.cli.run import main

    assert main(['--plant', 'emulator', '--mode', 'lockstep', '--no-record']) == 2
    assert 'real time only' in capsys.readouterr().err


def test_process_specs_for_the_emulator(tmp_path):
    from eha_control.cli.bringup import process_specs

    specs = process_specs({'eha_sim': {'seed': 3, 'noise': False}}, lockstep=False,
                          duration=2.0, summary_file=tmp_path / 's.json', plant='emulator',
                          device_port=47123)
    assert [s.name for s in specs] == ['eha_emulator', 'eha_sim', 'eha_controller',
                                       'eha_reference']
    emu = specs[0].command(tmp_path / 'p.yaml')
    assert '--ros-args' not in emu and emu[-6:] == ['--port', '47123', '--set',
                                                     'eha_sim.noise=false', '--set',
                                                     'eha_sim.seed=3'][-6:]
    drv = specs[1].command(tmp_path / 'p.yaml')
    assert ('eha_driver_node' in drv[0] or 'eha_sim.ros.driver_node' in drv) and \
        '__node:=eha_sim' in drv
    assert 'eha_sim:device_port:=47123' in drv and 'eha_sim:duration:=2.0' in drv
