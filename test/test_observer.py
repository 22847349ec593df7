"""The load-torque observer's signs, proven: eq. (20) holds at random states, and it converges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eha_control.core.model import EHAParams, rhs
from eha_control.core.observer import LoadObserver, ObserverGains
from eha_control.analysis.offline import simulate
from eha_control.params import config_path, load_params, parse_override


@pytest.mark.parametrize('mu', [1, 3, 5])
@pytest.mark.parametrize('trial', range(10))
def test_error_dynamics_eq20(mu: int, trial: int) -> None:
    """d/dt (mL - mL_hat) = -(mu Ka x2^(mu-1) x1 sin(d x1) / m) (mL - mL_hat) along the plant."""
    rng = np.random.default_rng(1000 * mu + trial)
    p = EHAParams(m=rng.uniform(0.2, 2), A=rng.uniform(2e-4, 1e-3), k=rng.uniform(1e3, 5e4),
                  b=rng.uniform(10, 500), d=rng.uniform(20, 80))
    obs = LoadObserver(p, ObserverGains(Ka=rng.uniform(1e3, 5e4), mu=mu))
    x = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.2, 0.2), rng.uniform(-1e6, 1e6)])
    obs.z = rng.uniform(-100, 300)
    mL = rng.uniform(20, 200)
    u = rng.uniform(-0.01, 0.01)
    xdot = rhs(0.0, x, u, p, mL * math.sin(p.d * x[0]))
    mL_hat = obs.estimate(x[0], x[1])
    ka = obs.gains.Ka
    # d mL_hat/dt = z' - Ka (x1' x2^mu + mu x1 x2^(mu-1) x2')
    d_hat = obs.z_dot(*x) - ka * (xdot[0] * x[1]**mu + mu * x[0] * x[1]**(mu - 1)
                                          * xdot[1])
    d_tilde = -d_hat
    rate = mu * ka * x[1]**(mu - 1) * x[0] * math.sin(p.d * x[0]) / p.m
    expected = -rate * (mL - mL_hat)
    assert d_tilde == pytest.approx(expected, rel=1e-9, abs=1e-9 * abs(rate * mL))
    assert rate >= 0.0 or abs(p.d * x[0]) > math.pi  # decays wherever |d x1| < pi


def test_observer_rejects_bad_gains() -> None:
    with pytest.raises(ValueError, match='mu'):
        LoadObserver(EHAParams(), ObserverGains(Ka=1.0, mu=2))
    with pytest.raises(ValueError, match='Ka'):
        LoadObserver(EHAParams(), ObserverGains(Ka=0.0, mu=1))


@pytest.mark.parametrize('k,b', [(0.0, 0.0), (2.0e4, 150.0)])
def test_observer_error_decays_in_closed_loop(k: float, b: float) -> None:
    """Paper gains at 50 kHz, noise off, mL = 60 N unknown: mL_hat -> mL, also with k, b != 0."""
    params = load_params(config_path('paper.yaml'))
    for node in ('eha_sim', 'eha_controller'):
        parse_override(f'{node}.k={k}', params)
        parse_override(f'{node}.b={b}', params)
    for node in ('eha_sim', 'eha_controller', 'eha_reference'):
        parse_override(f'{node}.rate_hz=50000.0', params)
    parse_override('eha_sim.noise=false', params)
    parse_override('eha_sim.mL=60.0', params)
    res = simulate(params, 0.6, 0)
    err = np.abs(res.mL_hat - res.mL)
    assert err[0] == pytest.approx(60.0)
    assert np.max(err[res.t > 0.3]) < 0.001 * 60.0


def test_observer_at_1khz_converges_to_a_small_bias() -> None:
    """At 1 kHz the estimate settles within 10 % (a ~4 % bias from the pressure dynamics
    inside each hold interval remains; see the README's design notes)."""
    params = load_params(config_path('eha.yaml'))
    parse_override('eha_sim.noise=false', params)
    res = simulate(params, 1.0, 1)
    err = np.abs(res.mL_hat - res.mL) / res.mL
    assert err[0] == pytest.approx(1.0)
    assert np.max(err[res.t > 0.5]) < 0.10
