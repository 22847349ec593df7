"""``eha bench --duration 1 --json`` (a subset of its phases): one JSON object with every
figure, sane types and bounds.  The realtime phases' bounds stay loose (timing on this
shared 2-core VM is noisy; ``test_ros_realtime`` judges the loop against a baseline).  The
pure figures are judged against this machine's Python speed measured in the same run
(``realtime_util.loop_ns``, the loop ``robot-class`` times), so they hold on a slow machine
and fail on a slow controller."""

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
#: every realtime phase's figures (eha_control.cli.bench.measure_run)
REALTIME_KEYS = ('status', 'rms_e1_um', 'offline_rms_e1_um', 'rms_over_offline',
                 'samples_planned', 'samples_published', 'published_pct', 'samples_fresh',
                 'samples_buffered', 'samples_uncovered', 'watchdog_trips', 'rtt_p50_us',
                 'rtt_p99_us', 'first_sample_s', 'cpu_percent', 'cpu_percent_total',
                 'cpu_percent_total_scaled', 'bag_complete', 'recorder_lag_p99_ms')
NODES = ('eha_sim', 'eha_controller', 'eha_reference')
#: the phases this test runs (all of them would take about two minutes: the others share the
#: code path, differing only in their ``eha run`` arguments, which test_run and the ROS tests
#: cover)
RUN = ('pure', 'executors', 'm1', 'default_recorder', 'default_stress', 'lockstep')


def _num(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: the pure figures per ns of ``loop_ns`` (one ``s += i`` iteration).  ``loop_ns`` is a best
#: of 5, so each figure is judged by its best of the bench's 5 fresh processes: best against
#: best, both the machine's quiet moments.  The ratio is not a constant of the code: it was
#: 91 (controller step) and 184 (plant step) on 2026-12-13; with the 5/4/16 timing and
#: issue 14's terms, 280-345 and 240-290 (2026-12-17, this VM, medians), and a fresh-clone
#: CI run on a loaded machine measured 510 from medians.  The bounds are about twice the
#: quiet figures: a step twice as slow as today's fails, a robot-class machine (110 ns per
#: iteration) passes with today's code.
STEP_PER_LOOP_NS = 650.0  #: min controller_step_us <= this * loop_ns / 1000
SIM_STEP_PER_LOOP_NS = 600.0
#: (2026-12-17: 708-880 from medians, i.e. factor x loop_ns; the bound is under half that)
OFFLINE_FACTOR_X_LOOP_NS = 330.0  #: max offline_realtime_factor >= this / loop_ns


def test_bench_json(tmp_path):
    from realtime_util import loop_ns_fresh

    speed_before = loop_ns_fresh()
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.pop('ROS_DOMAIN_ID', None)
    only = [a for p in RUN for a in ('--only', p)]
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'bench', '--duration', '1',
                        '--stress-duration', '2', *only, '--json'], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    print(json.dumps(m))

    mach = m['machine']
    assert mach['cores'] >= 1 and mach['python'].startswith('3.')
    assert isinstance(mach['rclpy'], str) and len(mach['load_average_at_start']) == 3
    assert _num(mach['python_loop_ns']) and mach['python_loop_ns'] > 0

    for phase in ('m1', 'default_recorder', 'default_stress'):
        rt = m[phase]
        assert rt['status'] == 'complete' and rt['exit_code'] == 0, rt
        for k in REALTIME_KEYS:
            assert k in rt, (phase, k)
        # the offline twin is the same loop: same timing as the run reports
        assert rt['samples_per_message'] == (1 if phase == 'm1' else 5), rt
        assert rt['samples_planned'] == 1001 if phase != 'default_stress' else 2001
        assert rt['samples_published'] >= 0.9 * rt['samples_planned'], rt
        assert rt['samples_fresh'] + rt['samples_buffered'] + rt['samples_uncovered'] \
            + rt['samples_idle'] + rt['samples_safe'] == rt['samples_published'], rt
        assert _num(rt['offline_rms_e1_um']) and 0 < rt['offline_rms_e1_um'] < 20, rt
        assert _num(rt['rms_e1_um']) and rt['rms_over_offline'] == pytest.approx(
            rt['rms_e1_um'] / rt['offline_rms_e1_um'], rel=0.01), rt
        assert 0.0 < rt['rtt_p50_us'] <= rt['rtt_p99_us'] < 1e6, rt
        assert 0.0 < rt['first_sample_s'] < 60.0, rt
        for n in NODES:
            assert _num(rt['cpu_percent'][n]) and 0.0 <= rt['cpu_percent'][n] < 200.0, rt
        assert 0.0 < rt['cpu_percent_total'] < 400.0
        assert rt['cpu_percent_total_scaled'] >= rt['cpu_percent_total']
    assert m['m1']['recorder'] is False and m['m1']['bag_complete'] is None
    for phase in ('default_recorder', 'default_stress'):
        assert m[phase]['recorder'] is True and 'eha_recorder' in m[phase]['cpu_percent']
        assert isinstance(m[phase]['bag_complete'], bool), m[phase]
    assert m['default_stress']['stress'].startswith(('stress-ng', 'two python'))
    assert set(m['realtime_comparison']) == {'m1', 'default_recorder', 'default_stress'}

    assert _num(m['lockstep_samples_per_s']) and m['lockstep_samples_per_s'] > 100.0

    # the pure figures against the machine's speed, measured before and after the bench in
    # fresh interpreters (the slower of the two: the bound is generous when the load
    # changed); before, 0 < step < 1000 us and factor > 1, which nothing could fail
    speed = max(speed_before, loop_ns_fresh())
    per = m['pure_per_process']
    assert len(per['controller_step_us']) == 5  # bench.PURE_PROCESSES
    assert m['controller_step_us'] == statistics.median(per['controller_step_us'])
    best = {'controller_step_us': min(per['controller_step_us']),
            'sim_step_us': min(per['sim_step_us']),
            'offline_realtime_factor': max(per['offline_realtime_factor'])}
    print(json.dumps({'loop_ns': speed, **best}))
    assert 0.0 < best['controller_step_us'] <= STEP_PER_LOOP_NS * speed / 1000.0, (m, speed)
    assert 0.0 < best['sim_step_us'] <= SIM_STEP_PER_LOOP_NS * speed / 1000.0, (m, speed)
    assert best['offline_realtime_factor'] >= OFFLINE_FACTOR_X_LOOP_NS / speed, (m, speed)

    ex = m['executors']
    for kind in ('single', 'events', 'events_batch'):
        assert 100.0 < ex[kind]['rate_hz'] < 1500.0, ex
        assert 0.0 < ex[kind]['cpu_percent_total'] < 400.0, ex
    assert ex['events_batch']['samples_per_message'] == 5
    rec = ex['events_batch_recorded']  # the same, and a listener on both topics
    assert 100.0 < rec['rate_hz'] < 1500.0 and set(rec['cpu_percent']) == {
        'ping', 'pong', 'listen'}, rec
    assert rec['cpu_percent_total'] == pytest.approx(sum(rec['cpu_percent'].values()), abs=0.2)
    # it hears every ping and every echo (the stop message included), nothing twice
    assert 2 * rec['returned'] <= rec['listener_received'] <= 2 * rec['sent'] + 1, rec
    assert ex['cpu_ratio_single_over_events'] > 0.0
    assert set(m['targets']) >= {'default_recorder_0_uncovered', 'controller_step_le_3us'}
    assert m['bench_wall_s'] < 240.0
    # every key docs/performance.md explains is in the output (phases: a phase of the bench)
    from eha_control.cli import bench

    out = _keys(m)
    not_run = [p for p in bench._PHASES if p not in RUN]

    def of_a_phase_not_run(key: str) -> bool:  # e.g. lockstep_samples_per_s_one_process
        return any(all(w in key for w in p.split('_')) for p in not_run if '_' in p)

    missing = [k for k in documented_keys() if k not in out and k not in bench._PHASES
               and not of_a_phase_not_run(k)]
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
    from eha_control.cli import bench

    assert {'machine', 'controller_step_us', 'lockstep_samples_per_s_one_process',
            'executors', 'targets', 'rms_over_offline'} <= set(keys)
    assert set(bench.REALTIME_PHASES) <= set(keys), 'every realtime phase is documented'


def test_pure_figures_are_medians_over_fresh_processes():
    from eha_control.cli.bench import measure_pure_processes

    m = measure_pure_processes(3)
    for key in ('controller_step_us', 'sim_step_us', 'offline_realtime_factor'):
        runs = m['pure_per_process'][key]
        assert len(runs) == 3 and all(_num(v) and v > 0 for v in runs), runs
        assert m[key] == statistics.median(runs), (key, runs)
    assert m['offline_samples'] == 2001
