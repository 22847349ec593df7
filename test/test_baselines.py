"""Baseline controllers (eha_control.core.baselines): laws, tuning rule, DOB, factory, closed loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from eha_control.analysis.compare import ripple
from eha_control.analysis.offline import simulate
from eha_control.core import laws
from eha_control.core.baselines import (
    DisturbanceObserver,
    DOBController,
    PIDController,
    _pid_sampled,
    make_controller,
    pid_gains,
    pid_target_poles,
)
from eha_control.core.controller import Controller
from eha_control.core.laws import CascadeGains, sigma_from_gains
from eha_control.core.model import EHAParams
from eha_control.params import ParamError, check, load_params, parse_override

CONFIG = Path(__file__).resolve().parent.parent / 'config'
P = EHAParams(k=150.0, b=12.0)  # k, b != 0 so every term of the laws is exercised


def _states(n: int, seed: int = 1) -> list[tuple[float, ...]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = (rng.uniform(-0.02, 0.02), rng.uniform(-0.2, 0.2), rng.uniform(-3e6, 3e6))
        ref = tuple(float(v) for v in rng.normal(0.0, [0.01, 0.1, 1.0, 10.0]))
        out.append((*x, ref, float(rng.uniform(0.0, 200.0)), float(rng.choice([-1.0, 1.0]))))
    return out


def _all_laws() -> list[tuple[str, object]]:
    g = CascadeGains(150.0, 2500.0, 8000.0)
    return [('cascade', laws.cascade_law(P, g)), ('sigma', laws.sigma_law(P, sigma_from_gains(g))),
            ('discrete', laws.discrete_law(P, (3.1e9, 2.2e7, 0.4), 1e-3))]


@pytest.mark.parametrize('state', _states(10))
@pytest.mark.parametrize(('name', 'law'), _all_laws())
def test_a_lumped_load_enters_the_laws_like_the_sine_load(state: tuple, name: str,
                                                          law: object) -> None:
    """The DOB's lumped force (bias) and the observer's sine load (amp) are one load model,
    tau_L = bias + amp sin(d x): where the load's rate term vanishes (x2 = 0 for the laws that
    differentiate tau_L along the state, x1d' = 0 for the discrete one, which takes it along
    the reference), bias = amp sin(d x) gives the same current."""
    x1, _x2, x3, ref, mL, s = state
    x2 = 0.0 if name != 'discrete' else _x2
    if name == 'discrete':
        ref = (ref[0], 0.0, ref[2], ref[3])
    where = ref[0] if name == 'discrete' else x1
    tau = mL * math.sin(P.d * where)
    with_amp = law(x1, x2, x3, *ref, 0.0, mL, s)
    with_bias = law(x1, x2, x3, *ref, tau, 0.0, s)
    assert with_bias[0] == pytest.approx(with_amp[0], rel=1e-12, abs=1e-15)
    assert with_bias[1] == pytest.approx(with_amp[1], rel=1e-12)


def test_sigma_and_cascade_kernels_agree_at_random_states() -> None:
    g = CascadeGains(150.0, 2500.0, 8000.0)
    cas, sig = laws.cascade_law(P, g), laws.sigma_law(P, sigma_from_gains(g))
    for x1, x2, x3, ref, mL, s in _states(20):
        a, b = cas(x1, x2, x3, *ref, 0.0, mL, s), sig(x1, x2, x3, *ref, 0.0, mL, s)
        assert b[0] == pytest.approx(a[0], rel=1e-9, abs=1e-14)


@pytest.mark.parametrize(('rate', 'w', 'zeta'), [(50000.0, 287.0, 0.7), (1000.0, 31.4, 2e-4),
                                                 (1000.0, 100.0, 0.2)])
def test_pid_rule_places_the_poles_on_the_sampled_model(rate: float, w: float,
                                                        zeta: float) -> None:
    p = EHAParams()
    dt = 1.0 / rate
    g = pid_gains(p, w, zeta, dt)
    phi, gam = _pid_sampled(p, dt)
    k = np.array([g.kp, g.kd, g.kpf, g.ki])  # state order (e1, e2, e3, integral)
    got = np.sort_complex(np.linalg.eigvals(phi - np.outer(gam, k)))
    want = np.sort_complex(np.array(pid_target_poles(p, w, zeta, dt)))
    # the double real pole is placed as a pair: compare the polynomials, then the moduli
    np.testing.assert_allclose(np.poly(got).real, np.poly(want).real, atol=1e-9)
    assert max(abs(got)) == pytest.approx(max(abs(want)), rel=1e-4)


@pytest.mark.parametrize(('rate', 'rel'), [(1.0e6, 0.01), (5.0e4, 0.1)])
def test_pid_rule_tends_to_continuous_pole_placement(rate: float, rel: float) -> None:
    """As T -> 0 the sampled rule tends to matching s^4 + a3 s^3 + a2 s^2 + a1 s + a0."""
    p = EHAParams()
    w, zeta = 287.0, 0.7
    g = pid_gains(p, w, zeta, 1.0 / rate)
    wh, kq = p.hydraulic_frequency, p.valve_gain * math.sqrt(p.Ps)
    a3 = 2 * zeta * wh + 2 * w  # (s + w)^2 (s^2 + 2 zeta wh s + wh^2)
    a1 = 2 * zeta * wh * w * w + 2 * w * wh * wh
    a0 = wh * wh * w * w
    assert g.kpf == pytest.approx((a3 - p.beta) / kq, rel=rel)
    assert g.kp == pytest.approx(a1 * p.m / (p.A * kq), rel=rel)
    assert g.ki == pytest.approx(a0 * p.m / (p.A * kq), rel=rel)


def test_dob_tracks_a_constant_force_with_its_bandwidth() -> None:
    """x2 constant, A x3 = d: d_hat(n) = d (1 - e^{-wq n T}) exactly (first-order Q)."""
    p, wq, dt, force = EHAParams(), 200.0, 1e-3, 80.0
    dob = DisturbanceObserver(p, wq, dt)
    est = [dob.update(0.001 * i, 0.05, force / p.A) for i in range(30)]
    n = np.arange(30)
    np.testing.assert_allclose(est, force * (1.0 - np.exp(-wq * dt * n)), rtol=1e-9, atol=1e-9)


def test_dob_stable_at_any_bandwidth() -> None:
    p = EHAParams()
    dob = DisturbanceObserver(p, 1e7, 1e-3)  # wq T = 1e4: forward Euler would explode
    est = [dob.update(0.0, 0.0, 1e5) for _ in range(5)]
    assert all(math.isfinite(e) and abs(e) <= 1e5 * p.A * (1 + 1e-12) for e in est)
    with pytest.raises(ValueError, match='bandwidth'):
        DisturbanceObserver(p, 0.0, 1e-3)


def test_factory_selects_by_parameter() -> None:
    params = load_params(CONFIG / 'eha.yaml')
    c = params['eha_controller']
    assert type(make_controller(c)) is Controller
    assert make_controller(c).cfg.observer is True
    assert make_controller({**c, 'controller': 'flatness'}).cfg.observer is False
    dob = make_controller({**c, 'controller': 'dob', 'dob_bandwidth': 55.0})
    assert isinstance(dob, DOBController) and dob.dob.wq == 55.0 and math.isnan(dob.mL_hat)
    pid = make_controller({**c, 'controller': 'pid'})
    assert isinstance(pid, PIDController) and math.isnan(pid.mL_hat)
    assert pid.dt == dob.dt == 1e-3
    assert pid.ref_time(0.5) == pytest.approx(0.5 + c['delay_comp'] * 1e-3 + c['lead_s'])
    with pytest.raises(ValueError, match='controller'):
        make_controller({**c, 'controller': 'lqr'})
    with pytest.raises(ParamError, match='eha_controller.controller'):
        check('eha_controller', 'controller', 'lqr')
    with pytest.raises(ParamError, match='dob_bandwidth'):
        check('eha_controller', 'dob_bandwidth', 0.0)


def _params(config: str, rate: float, case: int, sets: list[str]) -> dict:
    p = load_params(CONFIG / config)
    for node in ('eha_sim', 'eha_controller', 'eha_reference'):
        p[node]['rate_hz'] = rate
    p['eha_sim']['load_case'] = case
    for s in sets:
        parse_override(s, p)
    return p


@pytest.fixture(scope='module')
def paper_runs() -> dict[str, object]:
    """The paper's plant and gains at 50 kHz, case 1, 0.6 s: four controllers, same noise."""
    out = {}
    for name, sets in {
        'observer': [],
        'flatness': ['eha_controller.controller=flatness'],
        'dob_low': ['eha_controller.controller=dob', 'eha_controller.dob_bandwidth=10.0'],
        'dob_high': ['eha_controller.controller=dob', 'eha_controller.dob_bandwidth=150000.0'],
    }.items():
        out[name] = simulate(_params('paper.yaml', 50000.0, 1, sets), 0.6, 0)
    return out


@pytest.mark.slow
def test_dob_bandwidth_trade_off(paper_runs: dict) -> None:
    low, high = paper_runs['dob_low'], paper_runs['dob_high']
    assert low.metrics['stable'] and high.metrics['stable']
    # a 10 rad/s Q-filter misses the position-dependent load: far larger tracking error
    assert low.metrics['rms_e1_m'] > 10.0 * high.metrics['rms_e1_m']
    # the wide filter passes the pressure-sensor noise into the current
    assert ripple(high.t, high.u) > 1.3 * ripple(low.t, low.u)
    assert high.metrics['peak_abs_u_A'] > low.metrics['peak_abs_u_A']


def test_observer_off_loses_the_load(paper_runs: dict) -> None:
    obs, off = paper_runs['observer'], paper_runs['flatness']
    assert obs.metrics['rms_e1_m'] < 0.1 * off.metrics['rms_e1_m']
    assert np.all(off.mL_hat == 0.0)
    # without the load in x3*, the steady error is about tau / (m K1 K2) (eq. 17): 0.1-0.4 mm
    assert 1e-4 < off.metrics['max_abs_e1_m'] < 5e-4


@pytest.mark.parametrize(('config', 'rate', 'delay'), [('eha.yaml', 1000.0, None),
                                                       ('paper.yaml', 50000.0, 0)])
def test_pid_with_the_rule_is_stable_and_tracks(config: str, rate: float, delay: int) -> None:
    from eha_control.analysis.compare import pid_tuning

    w, z = pid_tuning(EHAParams(), rate)
    p = _params(config, rate, 2, ['eha_controller.controller=pid',
                                  f'eha_controller.pid_bandwidth={w}',
                                  f'eha_controller.pid_zeta={z}'])
    if delay is None:  # the file's own timing: deadline = command_delay (= delay_comp)
        delay = int(p['eha_sim']['command_delay'])
    res = simulate(p, 0.6 if rate > 10000 else 2.0, delay)
    assert res.metrics['stable']
    assert res.metrics['rms_e1_m'] < 20e-6  # < 0.2 % of the 15 mm amplitude
    assert np.all(np.isnan(res.mL_hat))
