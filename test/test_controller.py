"""The cascade law's signs, proven: the closed-loop errors obey eq. (17) exactly.

At random states, references and plant parameters with k, b != 0 (the paper's k = b = 0
hides sign errors in those terms), the controller's current is applied to the true plant
(true load known to the law) and the time derivative of the error vector e = [e1, e2, e3]
along that flow is compared with A_e e, A_e = [[-K1, 1, 0], [0, -K2, A/m], [0, 0, -K3]].
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from eha_control.core import laws
from eha_control.core.controller import ControllerConfig, LawOutput
from eha_control.core.laws import (CascadeGains, discrete_poles, place_discrete, sigma_from_gains,
                                   zoh_model)
from eha_control.core.model import EHAParams, rhs, sgn


def cascade_law(p, g, x1, x2, x3, ref, mL, s) -> LawOutput:
    """``laws.cascade_law`` at one state with the load tau_L = mL sin(d x1)."""
    return LawOutput(*laws.cascade_law(p, g)(x1, x2, x3, *ref, 0.0, mL, s))


def sigma_law(p, sigma, x1, x2, x3, ref, mL, s) -> LawOutput:
    return LawOutput(*laws.sigma_law(p, sigma)(x1, x2, x3, *ref, 0.0, mL, s))

RNG = np.random.default_rng(20201484)


def random_case(rng: np.random.Generator) -> tuple[EHAParams, CascadeGains, np.ndarray,
                                                    tuple[float, ...], float, float]:
    p = EHAParams(
        m=rng.uniform(0.2, 2.0), A=rng.uniform(2e-4, 1e-3), k=rng.uniform(1e3, 5e4),
        b=rng.uniform(10.0, 500.0), alpha=rng.uniform(1e10, 5e10), beta=rng.uniform(0.5, 10.0),
        gamma=rng.uniform(3e9, 1e10), kv=rng.uniform(0.5e-2, 2e-2), Ps=rng.uniform(5e6, 2e7),
        d=rng.uniform(20.0, 80.0),
    )
    g = CascadeGains(K1=rng.uniform(50, 400), K2=rng.uniform(500, 5000),
                     K3=rng.uniform(1000, 20000))
    x = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.1, 0.1), rng.uniform(-1e6, 1e6)])
    t0 = rng.uniform(0.0, 1.0)
    amp, w = rng.uniform(0.005, 0.02), rng.uniform(1.0, 15.0)
    mL = rng.uniform(20.0, 200.0)
    return p, g, x, (amp, w, t0), mL, rng.uniform(0.0, 1.0)


def ref_at(spec: tuple[float, ...], t: float) -> tuple[float, float, float, float]:
    amp, w, _ = spec
    return (amp * math.sin(w * t), amp * w * math.cos(w * t), -amp * w * w * math.sin(w * t),
            -amp * w**3 * math.cos(w * t))


def law_exact_sign(p, g, x, ref, mL):
    """Solve (11) with the sign of u consistent with u itself (sgn(u) = sgn(bracket))."""
    out = cascade_law(p, g, x[0], x[1], x[2], ref, mL, 1.0)
    if out.u < 0.0:
        out = cascade_law(p, g, x[0], x[1], x[2], ref, mL, -1.0)
    assert sgn(out.u) == sgn(out.bracket)
    return out


def errors(p, g, t, x, spec, mL):
    out = cascade_law(p, g, x[0], x[1], x[2], ref_at(spec, t), mL, 1.0)
    return np.array([out.e1, out.e2, out.e3])


@pytest.mark.parametrize('trial', range(25))
def test_error_dynamics_eq17(trial: int) -> None:
    p, g, x, spec, mL, _ = random_case(np.random.default_rng(trial))
    t = spec[2]
    ref = ref_at(spec, t)
    out = law_exact_sign(p, g, x, ref, mL)
    tau = mL * math.sin(p.d * x[0])
    xdot = rhs(t, x, out.u, p, tau)
    # d e / dt along the true flow (central difference in t and x together; e is smooth)
    h = 1e-7
    e_dot = (errors(p, g, t + h, x + h * xdot, spec, mL)
             - errors(p, g, t - h, x - h * xdot, spec, mL)) / (2 * h)
    e = np.array([out.e1, out.e2, out.e3])
    a_e = np.array([[-g.K1, 1.0, 0.0], [0.0, -g.K2, p.A / p.m], [0.0, 0.0, -g.K3]])
    expected = a_e @ e
    # relative to the size of the terms that make up each row
    scale = np.abs(a_e) @ np.abs(e) + 1e-12
    assert np.all(np.abs(e_dot - expected) <= 1e-5 * scale), (e_dot, expected)


def test_wrong_sign_in_k_term_is_caught() -> None:
    """The check above is able to fail: flip the sign of the spring term and it does."""
    p, g, x, spec, mL, _ = random_case(np.random.default_rng(7))
    t = spec[2]
    bad = EHAParams(**{**p.__dict__, 'k': -p.k})  # law uses -k, plant uses +k
    out = law_exact_sign(bad, g, x, ref_at(spec, t), mL)
    xdot = rhs(t, x, out.u, p, mL * math.sin(p.d * x[0]))
    h = 1e-7
    e_dot = (errors(p, g, t + h, x + h * xdot, spec, mL)
             - errors(p, g, t - h, x - h * xdot, spec, mL)) / (2 * h)
    e = errors(p, g, t, x, spec, mL)
    a_e = np.array([[-g.K1, 1.0, 0.0], [0.0, -g.K2, p.A / p.m], [0.0, 0.0, -g.K3]])
    scale = np.abs(a_e) @ np.abs(e) + 1e-12
    assert np.any(np.abs(e_dot - a_e @ e) > 1e-3 * scale)


@pytest.mark.parametrize('trial', range(10))
def test_sigma_form_equals_cascade(trial: int) -> None:
    """The E1, E2, E3 state-feedback form with s1..s3 from K1..K3 gives the same current."""
    p, g, x, spec, mL, _ = random_case(np.random.default_rng(100 + trial))
    ref = ref_at(spec, spec[2])
    for s in (1.0, -1.0):
        a = cascade_law(p, g, *x, ref, mL, s)
        b = sigma_law(p, sigma_from_gains(g), *x, ref, mL, s)
        assert b.u == pytest.approx(a.u, rel=1e-9, abs=1e-15)


def test_discrete_design_places_poles() -> None:
    cfg = ControllerConfig(design='discrete', pole_real=20.0, keep_mode=True)
    phi, gam = zoh_model(cfg.model, cfg.dt)
    poles = discrete_poles(cfg.model, cfg.dt, cfg.pole_real, cfg.keep_mode, cfg.pole_wn,
                           cfg.pole_zeta)
    k = place_discrete(phi, gam, poles)
    got = np.sort_complex(np.linalg.eigvals(phi - np.outer(gam, k)))
    want = np.sort_complex(np.array(poles))
    np.testing.assert_allclose(got, want, atol=1e-9)
    # keep_mode leaves the open-loop hydraulic pair untouched
    ol = np.linalg.eigvals(phi)
    pair = ol[np.abs(ol.imag) > 1e-6]
    np.testing.assert_allclose(np.sort_complex(got[np.abs(got.imag) > 1e-6]),
                               np.sort_complex(pair), atol=1e-12)
    assert abs(got[np.abs(got.imag) <= 1e-6][0] - math.exp(-20.0 * cfg.dt)) < 1e-9
