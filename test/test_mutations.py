"""Tests written against three plausible bugs that every other pure test lets through.

A mutation check of the pure tests (one plausible bug at a time) found them:

* the sign of beta in the discrete law's feed-forward flipped (noise-free RMS 0.98 -> 0.83 um:
  no test noticed, since every copy of the law changed together);
* the observer's Euler step taken with dt/2 (the mL bias moves 3.8 -> 2.4 N; only the 50 kHz
  paper-mode tests noticed);
* the pressure noise 100 times too small (one baseline test failed, by accident).

Each test here checks the public behaviour against an independently written reference, so
it fails on its bug whatever else changes with it.  The code under test is reached through
the small adapters at the top (``_law``, ``_observer``, ``_plant``): when an API moves,
adapt them, not the references.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from eha_control.core.model import EHAParams
from eha_control.params import config_path, load_params

# -- adapters: the code under test ------------------------------------------------------


def _law(p: EHAParams, gain: tuple[float, float, float], dt: float, x: tuple[float, ...],
         ref: tuple[float, float, float, float], mL_hat: float, sign_u: float) -> Any:
    """``discrete_law`` (the flatness feed-forward + discrete feedback) -> its ``LawOutput``,
    with the observer's load model tau_L = mL_hat sin(d x)."""
    from eha_control.core.controller import LawOutput
    from eha_control.core.laws import discrete_law

    return LawOutput(*discrete_law(p, gain, dt)(*x, *ref, 0.0, mL_hat, sign_u))


def _observer(p: EHAParams, Ka: float, mu: int, mL0: float, dt: float) -> Any:
    """A ``LoadObserver`` with a ``step(x1, x2, x3) -> mL_hat`` taking one sample at ``dt``."""
    from eha_control.core.observer import LoadObserver, ObserverGains

    gains = ObserverGains(Ka=Ka, mu=mu)
    if 'dt' in inspect.signature(LoadObserver).parameters:  # LoadObserver(model, gains, mL0, dt)
        obs = LoadObserver(p, gains, mL0, dt)
        obs.step = obs.update
    else:  # update(x1, x2, x3, dt)
        obs = LoadObserver(p, gains, mL0)
        obs.step = lambda x1, x2, x3: obs.update(x1, x2, x3, dt)
    return obs


def _plant(values: dict[str, Any]) -> Any:
    """The plant the sim node and ``offline.simulate`` build from validated values."""
    from eha_sim.config import plant_config
    from eha_sim.plant import Plant

    return Plant(plant_config(values))


# -- 1. the discrete law's feed-forward -------------------------------------------------


def _feed_forward(p: EHAParams, ref: tuple[float, float, float, float],
                  mL_hat: float) -> tuple[float, float, float]:
    """Written from the paper, not from the code: x3d from eq. (9) with the estimated load,
    its derivative along the reference, and the valve flow the reference needs,
    q_d = x3d' + alpha x1d' + beta x3d (the bracket of eq. (11) with x = xd)."""
    r0, r1, r2, r3 = ref
    tau = mL_hat * math.sin(p.d * r0)
    tau_dot = mL_hat * math.cos(p.d * r0) * p.d * r1
    x3d = (p.m * r2 + p.b * r1 + p.k * r0 + tau) / p.A
    x3d_dot = (p.m * r3 + p.b * r2 + p.k * r1 + tau_dot) / p.A
    q_d = x3d_dot + p.alpha * r1 + p.beta * x3d
    return x3d, x3d_dot, q_d


@pytest.mark.parametrize('beta_factor', [1.0, 1.0e5])
@pytest.mark.parametrize('ref', [
    (0.004, 0.03, -0.5, 2.0),
    (-0.007, -0.011, 0.9, -30.0),
], ids=['ref0', 'ref1'])
def test_discrete_law_feed_forward_is_x3d_dot_plus_alpha_x1d_dot_plus_beta_x3d(
        beta_factor: float, ref: tuple[float, float, float, float]) -> None:
    """On the reference (x = xd, so the feedback is zero) the law's bracket is the
    feed-forward valve flow, averaged over the hold interval; with beta 1e5 times the
    paper's the beta x3d term is most of it, so a flipped sign cannot hide.

    The law averages q_d over [t, t + dt] to first order (q_d + dt/2 q_d'), so the bracket
    is linear in dt: its value at dt -> 0 is q_d, its slope q_d'/2, with
    q_d' = alpha x1d'' + beta x3d' (the x1d'''' term is not in the reference)."""
    p = replace(EHAParams(), beta=EHAParams().beta * beta_factor)
    mL_hat = 75.0
    x3d, x3d_dot, q_d = _feed_forward(p, ref, mL_hat)
    q_d_dot = p.alpha * ref[2] + p.beta * x3d_dot
    if beta_factor > 1:  # (most of q_d)
        assert abs(p.beta * x3d) > 5.0 * abs(q_d - p.beta * x3d)
    x = (ref[0], ref[1], x3d)
    gain = (1.0e3, 2.0e2, 3.0e-1)  # (anything: e = 0)
    outs = {dt: _law(p, gain, dt, x, ref, mL_hat, 1.0) for dt in (1e-3, 2e-3)}
    for out in outs.values():
        assert out.x3_star == pytest.approx(x3d, rel=1e-12)
        assert (out.e1, out.e2) == (0.0, 0.0) and abs(out.e3) <= 1e-9 * abs(x3d)
    b1, b2 = outs[1e-3].bracket, outs[2e-3].bracket
    at_zero = 2.0 * b1 - b2  # (linear in dt)
    slope = (b2 - b1) / 1e-3
    assert at_zero == pytest.approx(q_d, rel=1e-9, abs=1e-15)
    assert slope == pytest.approx(0.5 * q_d_dot, rel=1e-6, abs=1e-12)
    # and u is that flow through the valve: u = q / (gamma kv sqrt(Ps - sgn(u) x3))
    root = math.sqrt(p.Ps - x3d)
    assert outs[1e-3].u == pytest.approx(b1 / (p.gamma * p.kv * root), rel=1e-12)


# -- 2. the load observer's Euler step --------------------------------------------------


@pytest.fixture(scope='module')
def trajectory() -> dict[str, Any]:
    """A recorded 1 kHz closed-loop trajectory (eha.yaml, case 2, noise on): the measured
    states the controller's observer saw."""
    from eha_control.analysis.offline import simulate

    values = load_params(config_path('eha.yaml'))
    values['eha_sim']['load_case'] = 2
    res = simulate(values, duration=0.4, delay=1)
    return {'y': np.asarray(res.y, dtype=float), 'dt': 1.0 / values['eha_sim']['rate_hz'],
            'values': values}


def _euler_reference(p: EHAParams, Ka: float, mu: int, mL0: float, dt: float,
                     y: np.ndarray) -> list[float]:
    """Eq. (18) integrated by forward Euler, written out: the estimate of sample k is taken
    from z_k before z moves on to z_{k+1} = z_k + dt z'(x_k, mL_hat_k); z_0 makes
    mL_hat_0 = mL0."""
    out = []
    z = mL0 + Ka * y[0, 0] * y[0, 1] ** mu
    for x1, x2, x3 in y:
        m_hat = z - Ka * x1 * x2**mu
        out.append(m_hat)
        force = -p.k * x1 - p.b * x2 + p.A * x3 - m_hat * math.sin(p.d * x1)
        z_dot = Ka * x2 ** (mu + 1) + mu * Ka * x2 ** (mu - 1) * x1 / p.m * force
        z = z + dt * z_dot
    return out


@pytest.mark.parametrize('Ka, mu, mL0', [(30000.0, 1, 0.0), (5.0e5, 3, 40.0)])
def test_load_observer_is_forward_euler_at_the_sample_period(trajectory: dict[str, Any],
                                                             Ka: float, mu: int,
                                                             mL0: float) -> None:
    """Sample by sample on a recorded trajectory: the same estimates as the hand-written
    Euler run (pins dt and which sample an estimate belongs to), and not those of dt/2 or of
    the estimate taken one sample late."""
    from eha_control.params import model_from

    p = model_from(trajectory['values']['eha_controller'])
    y, dt = trajectory['y'], trajectory['dt']
    want = _euler_reference(p, Ka, mu, mL0, dt, y)
    obs = _observer(p, Ka, mu, mL0, dt)
    got = [obs.step(float(a), float(b), float(c)) for a, b, c in y]
    scale = max(abs(v) for v in want)
    assert scale > 10.0  # (the estimate moves: a load of about 100 N)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * scale)
    # the references this rules out really differ (the check has teeth)
    half = _euler_reference(p, Ka, mu, mL0, dt / 2, y)
    assert max(abs(a - b) for a, b in zip(half, want)) > 1e-3 * scale
    assert max(abs(a - b) for a, b in zip(want[1:], want[:-1])) > 1e-6 * scale


# -- 3. the sensor noise levels ---------------------------------------------------------


@pytest.mark.parametrize('source', ['eha.yaml', 'paper.yaml', 'defaults'])
def test_sensor_noise_is_35_um_and_15_kpa(source: str) -> None:
    """Section 4 of the paper: sigma = 0.035 % of a 0.1 m range (35 um) and 0.15 % of a
    10 MPa range (15 kPa), velocity measured without noise.  From the sample standard
    deviation of what the plant measures at rest (20000 samples: the estimate is within
    0.5 % of sigma at one standard error; the bound is 3 %)."""
    from eha_control.params import defaults

    values = (defaults() if source == 'defaults' else load_params(config_path(source)))
    sim = dict(values['eha_sim'])
    sim['noise'] = True
    plant = _plant(sim)
    x_true = tuple(plant.x)
    y = np.array([plant.measure() for _ in range(20000)])
    err = y - np.array(x_true)
    assert np.std(err[:, 0], ddof=1) == pytest.approx(35e-6, rel=0.03)
    assert np.std(err[:, 2], ddof=1) == pytest.approx(15e3, rel=0.03)
    assert np.all(err[:, 1] == 0.0)
    assert abs(np.mean(err[:, 0])) < 4 * 35e-6 / math.sqrt(len(err))  # unbiased
    assert abs(np.mean(err[:, 2])) < 4 * 15e3 / math.sqrt(len(err))
