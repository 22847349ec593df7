"""eha robust: the vectorised batch is offline.simulate over arrays of runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eha_control.analysis.offline import simulate
from eha_control.params import load_params, parse_override
from eha_control.analysis.robust import DRAWN, draw_factors, simulate_batch, summary
from eha_control.cli.robust import main

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def _params(config: str, rate: float, case: int, sets: list[str] = ()) -> dict:
    p = load_params(CONFIG / config)
    for node in ('eha_sim', 'eha_controller', 'eha_reference'):
        p[node]['rate_hz'] = rate
    p['eha_sim']['load_case'] = case
    for s in sets:
        parse_override(s, p)
    return p


def _scalar_params(params: dict, factors: dict, i: int, seed: int) -> dict:
    q = {node: dict(v) for node, v in params.items()}
    for name, f in factors.items():
        q['eha_sim'][name] = params['eha_sim'][name] * float(f[i])
    q['eha_sim']['seed'] = seed
    return q


CASES = [
    # (config, rate, delay, case, overrides, duration)
    ('eha.yaml', 1000.0, 1, 2, [], 1.0),  # discrete design, delay_comp 1, trapezoid observer
    ('eha.yaml', 1000.0, 1, 1, ['eha_controller.sign_mode=numerator',
                                'eha_controller.lead_s=0.0005'], 0.6),
    ('paper.yaml', 20000.0, 0, 1, [], 0.3),  # the paper's cascade law
    ('paper.yaml', 20000.0, 1, 2, ['eha_controller.delay_comp=1', 'eha_controller.design=poles',
                                   'eha_controller.pole_real=200.0',
                                   'eha_controller.pole_wn=3000.0'], 0.3),
    ('eha.yaml', 1000.0, 1, 1, ['eha_controller.controller=flatness'], 0.5),  # observer off
    # issue 14 at the live loop's timing: position regression, observer hold correction and
    # feedback filter (eha.yaml), M = 5 samples per message, deadline 4, horizon 16
    ('eha.yaml', 1000.0, 4, 2, ['eha_sim.samples_per_message=5', 'eha_sim.command_delay=4',
                                'eha_controller.delay_comp=4', 'eha_controller.horizon=16'], 1.0),
    # the filter through sign_mode numerator's two branches, M = 2
    ('eha.yaml', 1000.0, 2, 1, ['eha_sim.samples_per_message=2', 'eha_sim.command_delay=2',
                                'eha_controller.delay_comp=2', 'eha_controller.horizon=8',
                                'eha_controller.sign_mode=numerator'], 0.6),
    # the three terms off
    ('eha.yaml', 1000.0, 3, 1, ['eha_sim.samples_per_message=4', 'eha_sim.command_delay=3',
                                'eha_controller.delay_comp=3', 'eha_controller.horizon=12',
                                'eha_controller.flow_adapt_regression=velocity',
                                'eha_controller.observer_hold_correction=false',
                                'eha_controller.feedback_filter=0.0'], 0.6),
]


@pytest.mark.parametrize(('config', 'rate', 'delay', 'case', 'sets', 'duration'), CASES)
def test_batch_columns_equal_offline_simulate(config: str, rate: float, delay: int, case: int,
                                              sets: list[str], duration: float) -> None:
    params = _params(config, rate, case, sets)
    factors = draw_factors(3, 0.2, seed=11)
    res = simulate_batch(params, factors, duration, delay, record=True)
    assert res.x is not None and res.x.shape == (len(res.t), 3, 3)
    for i in range(3):
        ref = simulate(_scalar_params(params, factors, i, int(res.seeds[i])), duration, delay)
        assert len(ref.t) == len(res.t)
        np.testing.assert_allclose(res.x[:, i, 0], ref.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.x[:, i, 1], ref.x[:, 1], rtol=0, atol=1e-7)
        np.testing.assert_allclose(res.x[:, i, 2], ref.x[:, 2], rtol=0, atol=1e-2)
        np.testing.assert_allclose(res.u[:, i], ref.u, rtol=0, atol=1e-12)
        m = ref.metrics
        assert bool(res.stable[i]) == m['stable']
        assert res.rms_e1_m[i] == pytest.approx(m['rms_e1_m'], rel=1e-9)
        assert res.max_abs_e1_m[i] == pytest.approx(m['max_abs_e1_m'], rel=1e-9)
        assert res.peak_abs_u_A[i] == pytest.approx(m['peak_abs_u_A'], rel=1e-12)
        assert res.rms_u_A[i] == pytest.approx(m['rms_u_A'], rel=1e-9)


@pytest.mark.parametrize('flow_adapt', ['true', 'false'])
def test_batch_equals_offline_with_and_without_flow_adapt(flow_adapt: str) -> None:
    """The valve-flow gain estimator (flow_adapt.py) runs vectorised too."""
    from eha_control.params import SCHEMA

    if 'flow_adapt' not in SCHEMA['eha_controller']:
        pytest.skip('eha_controller.flow_adapt is not in this tree')
    params = _params('eha.yaml', 1000.0, 2, [f'eha_controller.flow_adapt={flow_adapt}'])
    factors = draw_factors(3, 0.2, seed=5)
    res = simulate_batch(params, factors, 1.0, 1, record=True)
    for i in range(3):
        ref = simulate(_scalar_params(params, factors, i, int(res.seeds[i])), 1.0, 1)
        np.testing.assert_allclose(res.x[:, i, 0], ref.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.u[:, i], ref.u, rtol=0, atol=1e-12)
        assert res.rms_e1_m[i] == pytest.approx(ref.metrics['rms_e1_m'], rel=1e-9)


def test_spread_zero_same_seed_gives_identical_columns() -> None:
    params = _params('eha.yaml', 1000.0, 1)
    factors = draw_factors(4, 0.0, seed=3)
    assert all(np.all(f == 1.0) for f in factors.values())
    res = simulate_batch(params, factors, 0.5, 1, seeds=np.full(4, 5), record=True)
    ref = simulate(_scalar_params(params, factors, 0, 5), 0.5, 1)
    for i in range(4):
        np.testing.assert_array_equal(res.x[:, i, :], res.x[:, 0, :])
    np.testing.assert_allclose(res.x[:, 0, 0], ref.x[:, 0], rtol=0, atol=1e-9)


def test_draws_are_uniform_within_the_spread() -> None:
    f = draw_factors(4000, 0.2, seed=0)
    assert set(f) == set(DRAWN)
    for v in f.values():
        assert v.shape == (4000,)
        assert 0.8 <= v.min() < 0.81 and 1.19 < v.max() <= 1.2
        assert abs(v.mean() - 1.0) < 0.01
    assert not np.array_equal(f['alpha'], f['m'])  # independent draws
    with pytest.raises(ValueError, match='spread'):
        draw_factors(3, 1.0, seed=0)


def test_unstable_runs_are_reported_like_offline() -> None:
    """The paper's gains at 1 kHz with an uncompensated sample of delay: most runs end on the
    current limit; each run's verdict is offline.simulate's, and the summary counts them."""
    params = _params('paper.yaml', 1000.0, 1)
    factors = draw_factors(5, 0.1, seed=1)
    res = simulate_batch(params, factors, 1.0, 1)
    verdicts = [simulate(_scalar_params(params, factors, i, int(res.seeds[i])), 1.0, 1)
                .metrics['stable'] for i in range(5)]
    assert list(res.stable) == verdicts
    assert not all(verdicts)
    s = summary(res)
    assert s['stable_fraction'] == sum(verdicts) / 5
    assert len(s['unstable_runs']) == 5 - sum(verdicts)


def test_batch_rejects_non_flatness_controllers() -> None:
    params = _params('eha.yaml', 1000.0, 1, ['eha_controller.controller=pid'])
    with pytest.raises(ValueError, match='not vectorised'):
        simulate_batch(params, draw_factors(2, 0.1, seed=1), 0.2, 1)


def test_main_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(['--params', str(CONFIG / 'eha.yaml'), '--n', '16', '--spread', '0.05',
               '--duration', '0.5', '--seed', '4', '--json'])
    out = json.loads(capsys.readouterr().out)
    # 16 runs within +-5 % of the nominal eha.yaml plant, whose design holds +-20 % (eha
    # check, test_sim_targets): every one must be stable, and the exit code say so (before,
    # rc == (0 if stable_fraction == 1.0 else 1) passed for a design that failed every run)
    assert out['stable_fraction'] == 1.0 and not out['unstable_runs'], out
    assert rc == 0
    assert out['runs'] == 16 and out['spread'] == 0.05 and out['draw_seed'] == 4
    r = out['rms_e1_m']
    assert 0.0 < r['best'] <= r['median'] <= r['p95'] <= r['worst'] < 1e-3
    assert out['realtime_factor'] > 0
    assert set(out['worst_run']['factors']) == set(DRAWN)


def test_main_bad_usage(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['--params', str(CONFIG / 'eha.yaml'), '--set', 'eha_sim.m=-1.0']) == 2
    assert 'eha_sim.m' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(['--spread', '1.5'])
    assert exc.value.code == 2
