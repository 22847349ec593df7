"""``eha bench --duration 1 --json``: one JSON object with every figure, sane types and
bounds.  The realtime phases' bounds stay loose (timing on this shared 2-core VM is noisy;
``test_ros_realtime`` judges the loop against a baseline).  The pure figures are judged
against this machine's Python speed measured in the same run (``realtime_util.loop_ns``, the
loop ``robot-class`` times), so they hold on a slow machine and fail on a slow controller."""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
REALTIME_KEYS = ('loop_rate_hz', 'period_p50_us', 'period_p99_us', 'period_max_us',
                 'rtt_p50_us', 'rtt_p99_us', 'lost_commands', 'cpu_percent',
                 'cpu_percent_total')
NODES = ('eha_sim', 'eha_controller', 'eha_reference')


def _num(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: the pure figures per ns of ``loop_ns`` (one ``s += i`` iteration), from the README's
#: bench round (2026-12-13: controller_step 3.37 us, sim_step 6.81 us, offline realtime
#: factor 59.5) on this VM at 37 ns per iteration (robot-class --show): 91, 184 and 2200.
#: The bounds are 2.2x (steps) and 2.75x (factor) those: a controller step twice as slow as
#: today's fails here, and a robot-class machine (110 ns) still passes with today's code.
#: (Measured in this test at load average 2.8: 114, 217 and 1394.)
STEP_PER_LOOP_NS = 200.0  #: controller_step_us <= this * loop_ns / 1000
SIM_STEP_PER_LOOP_NS = 400.0
OFFLINE_FACTOR_X_LOOP_NS = 800.0  #: offline_realtime_factor >= this / loop_ns


def test_bench_json(tmp_path):
    from realtime_util import loop_ns_fresh

    speed_before = loop_ns_fresh()
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.pop('ROS_DOMAIN_ID', None)
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'bench', '--duration', '1',
                        '--json'], env=env, cwd=tmp_path, capture_output=True, text=True,
                       timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    print(json.dumps(m))

    mach = m['machine']
    assert mach['cores'] >= 1 and mach['python'].startswith('3.')
    assert isinstance(mach['rclpy'], str) and len(mach['load_average_at_start']) == 3

    for phase in ('realtime', 'realtime_recorder'):
        rt = m[phase]
        assert rt['status'] == 'complete', rt
        for k in REALTIME_KEYS:
            assert k in rt, (phase, k)
        assert 500.0 < rt['loop_rate_hz'] < 1500.0, rt
        assert 0.0 < rt['period_p50_us'] <= rt['period_p99_us'] <= rt['period_max_us'], rt
        assert 500.0 < rt['period_p50_us'] < 2000.0, rt
        assert 0.0 < rt['rtt_p50_us'] <= rt['rtt_p99_us'] < 1e6, rt
        assert isinstance(rt['lost_commands'], int) and rt['lost_commands'] >= 0
        for n in NODES:
            assert _num(rt['cpu_percent'][n]) and 0.0 <= rt['cpu_percent'][n] < 200.0, rt
        assert 0.0 < rt['cpu_percent_total'] < 400.0
    one = m['realtime_one_process']
    assert one['status'] == 'complete' and one['one_process'] is True, one
    assert 500.0 < one['loop_rate_hz'] < 1500.0, one
    assert set(one['cpu_percent']) == {'eha_composed', 'eha_run'}, one
    assert one['cpu_percent_total'] == one['cpu_percent']['eha_composed']
    for phase, prio, delay in (('realtime_fifo', 50, 1), ('realtime_delay2', 0, 2),
                               ('realtime_delay2_fifo', 50, 2)):
        rt = m[phase]
        assert rt['status'] == 'complete', rt
        assert rt['realtime_priority'] == prio and rt['command_delay'] == delay, rt
        assert rt['sim_realtime_priority_applied'] in (0, prio), rt
        assert 500.0 < rt['loop_rate_hz'] < 1500.0, rt
    alone = m['realtime_nodes_only']  # no eha run: CPU of the three node processes alone
    assert alone['status'] == 'complete', alone
    assert set(alone['cpu_percent']) == set(NODES), alone
    assert all(0.0 < v < 200.0 for v in alone['cpu_percent'].values()), alone
    assert alone['cpu_percent_total'] == pytest.approx(sum(alone['cpu_percent'].values()),
                                                       abs=0.2)
    assert alone['cpu_window_s'] > 0.5 and 500.0 < alone['loop_rate_hz'] < 1500.0, alone
    assert 0.0 < alone['rtt_p50_us'] <= alone['rtt_p99_us'], alone
    assert set(m['realtime_comparison']) == {'realtime', 'realtime_recorder',
                                             'realtime_one_process', 'realtime_fifo',
                                             'realtime_delay2', 'realtime_delay2_fifo',
                                             'realtime_nodes_only'}
    assert all(_num(v['rms_e1_um']) for k, v in m['realtime_comparison'].items()
               if k != 'realtime_nodes_only')  # (no monitor: no RMS)
    assert 'eha_recorder' in m['realtime_recorder']['cpu_percent']
    assert 'eha_recorder' not in m['realtime']['cpu_percent']

    assert _num(m['lockstep_samples_per_s']) and m['lockstep_samples_per_s'] > 100.0
    assert m['lockstep_one_process']['status'] == 'complete'
    assert _num(m['lockstep_samples_per_s_one_process'])
    assert m['lockstep_samples_per_s_one_process'] > 100.0
    alone = m['lockstep_nodes_only']
    assert alone['three_processes']['status'] == 'complete', alone
    assert alone['one_process']['status'] == 'complete', alone
    assert alone['three_processes']['processes'] == 3 and alone['one_process']['processes'] == 1
    assert m['lockstep_nodes_only_samples_per_s'] > 100.0
    assert m['lockstep_nodes_only_samples_per_s_one_process'] > 100.0

    # the pure figures against the machine's speed, measured before and after the bench in
    # fresh interpreters (the slower of the two: the bound is generous when the load
    # changed); before, 0 < step < 1000 us and factor > 1, which nothing could fail
    speed = max(speed_before, loop_ns_fresh())
    print(json.dumps({'loop_ns': speed, 'controller_step_us': m['controller_step_us'],
                      'sim_step_us': m['sim_step_us'],
                      'offline_realtime_factor': m['offline_realtime_factor']}))
    assert 0.0 < m['controller_step_us'] <= STEP_PER_LOOP_NS * speed / 1000.0, (m, speed)
    per = m['pure_per_process']
    assert len(per['controller_step_us']) == 5  # bench.PURE_PROCESSES
    assert m['controller_step_us'] == statistics.median(per['controller_step_us'])
    assert 0.0 < m['sim_step_us'] <= SIM_STEP_PER_LOOP_NS * speed / 1000.0, (m, speed)
    assert m['offline_realtime_factor'] >= OFFLINE_FACTOR_X_LOOP_NS / speed, (m, speed)

    ex = m['executors']
    for kind in ('single', 'events'):
        assert 200.0 < ex[kind]['rate_hz'] < 1500.0, ex
        assert 0.0 < ex[kind]['cpu_percent_total'] < 400.0, ex
    assert ex['cpu_ratio_single_over_events'] > 0.0
    assert set(m['targets']) >= {'realtime_0_lost', 'controller_step_le_3us'}
    assert m['bench_wall_s'] < 150.0
    # every key docs/performance.md explains is in the output (the doc's figures name them)
    missing = [k for k in documented_keys() if k not in _keys(m)]
    assert not missing, f'docs/performance.md names keys eha bench does not print: {missing}'


def _keys(obj: object) -> set[str]:
    """Every key at any depth of a JSON object."""
    out: set[str] = set()
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.add(k)
            out |= _keys(v)
    elif isinstance(obj, list):
        for v in obj:
            out |= _keys(v)
    return out


def documented_keys() -> list[str]:
    """The keys in the first column of docs/performance.md's "What it measures" table
    (``a.*`` is the phase ``a``; ``..._x`` is the previous key + ``_x``)."""
    text = (REPO / 'docs' / 'performance.md').read_text(encoding='utf-8')
    table = text.split('| key | how |', 1)[1].split('\n\n', 1)[0]
    out: list[str] = []
    for row in table.strip().splitlines()[1:]:
        for name in re.findall(r'`([^`]+)`', row.split('|')[1]):
            name = name.removesuffix('.*')
            if name.startswith('..._') and out:
                name = out[-1] + name[3:]
            out.append(name)
    assert len(out) > 20, out
    return out


def test_the_documented_keys_are_read() -> None:
    keys = documented_keys()
    assert {'machine', 'realtime', 'realtime_delay2_fifo', 'controller_step_us',
            'lockstep_samples_per_s_one_process', 'executors', 'targets'} <= set(keys)


def test_pure_figures_are_medians_over_fresh_processes():
    from eha_control.cli.bench import measure_pure_processes

    m = measure_pure_processes(3)
    for key in ('controller_step_us', 'sim_step_us', 'offline_realtime_factor'):
        runs = m['pure_per_process'][key]
        assert len(runs) == 3 and all(_num(v) and v > 0 for v in runs), runs
        assert m[key] == statistics.median(runs), (key, runs)
    assert m['offline_samples'] == 2001
