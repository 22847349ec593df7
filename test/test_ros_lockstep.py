"""Lockstep mode: a ROS run with a seed equals ``offline.simulate`` with the same seed,
parameters and loop timing (samples per message, deadline, horizon) — the sim's ground-truth
x1 within 1e-9 m at every sample, and the currents the controller planned."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from ros_util import (MODULES, REPO, STABLE_SETS, Listener, eha_run_cmd, has_sample,
                      params_with, poll, ros_env, series_points, start_nodes, stop_all,
                      write_params)

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

from eha_control.analysis import offline  # noqa: E402
from eha_msgs_py import contract as C  # noqa: E402

DURATION = 1.0
SETS = STABLE_SETS + ('eha_sim.seed=7', 'eha_sim.load_case=2')


def test_the_test_configuration_is_stable_offline():
    r = offline.simulate(params_with(SETS), 3.0, delay=1)
    assert r.metrics['stable'], r.metrics
    assert r.metrics['rms_e1_m'] < 3e-3


#: horizons are run on the shipped design (config/eha.yaml, its base sets below): the test's
#: paper-structure 'poles' design saturates with a long horizon, and the plant's soft limits
#: (node-local, not modelled offline) then act in the node and not in the twin
SHIPPED = ('eha_sim.seed=7', 'eha_sim.load_case=2', 'eha_sim.k=2000.0', 'eha_controller.k=2000.0')
TIMINGS = [  # (extra parameters, x1 tolerance, base)
    ((), 1e-9, None),
    (('eha_controller.lead_s=0.0005',), 1e-7, None),
    (('eha_sim.command_delay=2', 'eha_controller.delay_comp=2', 'eha_sim.k=2000.0',
      'eha_controller.k=2000.0'), 1e-9, None),
    (('eha_sim.samples_per_message=5', 'eha_sim.command_delay=4', 'eha_controller.delay_comp=4',
      'eha_controller.horizon=16', 'eha_reference.preview=64'), 1e-9, 'eha.yaml'),
    (('eha_sim.samples_per_message=3', 'eha_sim.command_delay=2', 'eha_controller.delay_comp=2',
      'eha_controller.horizon=6', 'eha_reference.preview=40'), 1e-9, 'eha.yaml'),
]


@pytest.mark.parametrize('extra,atol,base', TIMINGS,
                         ids=['on-grid', 'off-grid-lead', 'delay-2', 'M5-d4-H16', 'M3-d2-H6'])
def test_lockstep_run_equals_offline_simulate(tmp_path, extra, atol, base, domain):
    # on the grid the wire carries the offline reference values: equal to 1e-9 m (in fact to
    # rounding).  An off-grid lead makes the controller extrapolate the grid point before the
    # needed time (Taylor, 3rd order, ~1e-12 m of reference error) where offline evaluates
    # the profile exactly; the closed loop carries that to ~2e-8 m over a second.
    values = (params_with(SETS + extra) if base is None else
              params_with(SHIPPED + extra, base=REPO / 'config' / base))
    ref = offline.simulate(values, DURATION, delay=values['eha_sim']['command_delay'])
    n = len(ref.t)
    pf = write_params(tmp_path / 'p.yaml', values)
    sim_args = ['-p', f'duration:={DURATION}', '-p', 'wait_for_subscribers:=1',
                '-p', f'summary_file:={tmp_path / "summary.json"}']
    dt_ns = round(1e9 / values['eha_sim']['rate_hz'])
    last_ns = (n - 1) * dt_ns
    with Listener(domain, [C.GROUND_TRUTH, C.CONTROLLER_STATE]) as lis:
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=True,
                            extra={'eha_sim': sim_args})
        try:
            truth = lis.wait_until(C.GROUND_TRUTH.name, has_sample(last_ns), timeout=90.0)
            ctrl = lis.wait_until(C.CONTROLLER_STATE.name, has_sample(last_ns), timeout=10.0)
        finally:
            codes = stop_all(procs)
    assert codes == {k: 0 for k in MODULES}, {k: p.output()[-2000:] for k, p in procs.items()}
    x1 = {}
    for t, pos in series_points(truth).items():
        k, rem = divmod(t, dt_ns)
        assert rem == 0
        x1[k] = pos[0]
    assert sorted(x1) == list(range(n)), 'every sample exactly once (ground truth is deep)'
    got = np.array([x1[k] for k in range(n)])
    np.testing.assert_allclose(got, ref.x[:, 0], rtol=0.0, atol=atol)
    # the controller's side too: the current planned for each sample is the offline one
    u = {t // dt_ns: pos[5] for t, pos in series_points(ctrl).items()}
    ks = sorted(k for k in u if k < n)
    np.testing.assert_allclose([u[k] for k in ks], ref.u[ks], rtol=0.0, atol=1e-9 if atol <= 1e-9
                               else 1e-5)
    summary = json.loads((tmp_path / 'summary.json').read_text())
    assert summary['samples_published'] == n and summary['samples_uncovered'] == 0
    assert summary['samples_fresh'] + summary['samples_idle'] == n


def test_eha_run_lockstep_json_matches_offline_metrics(tmp_path, domain):
    values = params_with(SETS)
    ref = offline.simulate(values, DURATION, delay=1).metrics
    pf = write_params(tmp_path / 'p.yaml', values)
    r = subprocess.run(eha_run_cmd('--params', str(pf), '--mode', 'lockstep',
                                   '--duration', str(DURATION), '--json'),
                       env=ros_env(domain), cwd=REPO, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    assert m['status'] == 'complete' and m['samples'] == ref['samples'], m
    assert m['rms_e1_m'] == pytest.approx(ref['rms_e1_m'], abs=1e-9)
    assert m['max_abs_e1_m'] == pytest.approx(ref['max_abs_e1_m'], abs=1e-9)
    assert m['stable'] == ref['stable']
    assert m['samples_uncovered'] == 0 and m['rate_hz'] > 0
    assert m['rtt_p50_s'] is not None and m['rtt_p50_s'] <= m['rtt_p99_s']


def test_one_process_lockstep_equals_offline_simulate(tmp_path, domain):
    """``eha_composed`` (the three nodes in one process, one executor) is the same loop:
    x1 and u at every sample as ``offline.simulate`` (1e-9), seen through DDS from outside;
    its node-prefixed ``-p`` values reach the sim only."""
    from ros_util import NodeProcess

    values = params_with(SETS)
    ref = offline.simulate(values, DURATION, delay=1)
    n = len(ref.t)
    pf = write_params(tmp_path / 'p.yaml', values)
    args = ['--ros-args', '--params-file', str(pf), '-p', 'use_sim_time:=true',
            '-p', f'eha_sim:duration:={DURATION}', '-p', 'eha_sim:wait_for_subscribers:=1',
            '-p', f'eha_sim:summary_file:={tmp_path / "summary.json"}']
    dt_ns = round(1e9 / values['eha_sim']['rate_hz'])
    last_ns = (n - 1) * dt_ns
    with Listener(domain, [C.GROUND_TRUTH, C.CONTROLLER_STATE]) as lis:
        proc = NodeProcess('eha_composed', args, domain, tmp_path,
                           module='eha_sim.ros.composed')
        try:  # (the node names while they run: the process exits at the end of the run)
            lis.wait_until(C.GROUND_TRUTH.name, lambda m: len(m) >= 1, timeout=90.0)
            # the graph learns node names from each participant's discovery info, which may
            # come after the first sample on a busy host: ask until they are there
            want, names = {'eha_sim', 'eha_controller', 'eha_reference'}, set()

            def named() -> bool:  # (the names seen while the process runs)
                names.update(nm for nm, _ns in lis.node.get_node_names_and_namespaces())
                return want <= names or proc.proc.poll() is not None

            poll(named, 10.0, 0.05)
            truth = lis.wait_until(C.GROUND_TRUTH.name, has_sample(last_ns), timeout=90.0)
            ctrl = lis.wait_until(C.CONTROLLER_STATE.name, has_sample(last_ns), timeout=10.0)
        finally:
            code = proc.stop()
    assert code == 0, proc.output()[-2000:]
    assert want <= names, names
    x1 = {t // dt_ns: pos[0] for t, pos in series_points(truth).items()}
    assert sorted(x1) == list(range(n))
    np.testing.assert_allclose([x1[k] for k in range(n)], ref.x[:, 0], rtol=0.0, atol=1e-9)
    u = {t // dt_ns: pos[5] for t, pos in series_points(ctrl).items()}
    ks = sorted(k for k in u if k < n)
    assert len(ks) >= n - 1
    np.testing.assert_allclose([u[k] for k in ks], ref.u[ks], rtol=0.0, atol=1e-9)
    summary = json.loads((tmp_path / 'summary.json').read_text())
    assert summary['samples_published'] == n and summary['samples_uncovered'] == 0


@pytest.mark.realtime
def test_eha_run_one_process_realtime(tmp_path, domain):
    """``eha run --one-process`` in real time: one ``eha_composed`` process, a complete run,
    a stable loop (timing is not asserted: the numbers belong to ``eha bench``).  The shipped
    timing (config/eha.yaml): a sample per message has no horizon to ride through a wake-up
    that comes late, which one process sharing its executor has many of."""
    values = params_with(SHIPPED, base=REPO / 'config' / 'eha.yaml')
    pf = write_params(tmp_path / 'p.yaml', values)
    r = subprocess.run(eha_run_cmd('--params', str(pf), '--one-process', '--duration', '1',
                                   '--json'),
                       env=ros_env(domain), cwd=REPO, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    assert m['status'] == 'complete' and m['one_process'] is True, m
    assert set(m['exit_codes']) == {'eha_composed'}, m['exit_codes']
    assert m['stable'] and m['samples'] > 500, m
    assert set(m['cpu_percent']) == {'eha_composed', 'eha_run'}
