"""One source, two compilations: every kernel gives the same numbers on floats and on arrays.

(Bit for bit on this machine; the checks allow 1e-12 relative, since NumPy may evaluate sin
and sqrt with its own vectorised routines elsewhere.)

``eha_control.core.backend`` compiles each kernel factory for floats (``sel`` becomes a
conditional expression) and for NumPy arrays (``sel`` is ``numpy.where``).  The scalar loop and
the vectorised batch therefore run the same code; these tests check that the two compilations
agree, and that the scalar one evaluates only the branch ``sel`` chooses.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from eha_control import params
from eha_control.core import laws
from eha_control.core.backend import SCALAR, VECTOR, kernel, sel
from eha_control.core.controller import Controller
from eha_control.core.flow_adapt import FlowGainEstimator
from eha_control.core.model import EHAParams, ETDIntegrator
from eha_control.core.observer import LoadObserver, ObserverGains

P = EHAParams(k=2e4, b=60.0)


def _controller(**changes: object) -> Controller:
    values = params.load_params(params.config_path('eha.yaml'))['eha_controller']
    return Controller(replace(params.controller_config(values), **changes))


@kernel
def _divide(limit: float):  # noqa: ANN202 - a test kernel
    def f(a, b):  # noqa: ANN001, ANN202
        return sel(b != 0.0, a / b, limit)
    return f


def test_sel_runs_only_the_chosen_branch_on_floats() -> None:
    f = _divide.scalar(7.0)
    assert f(1.0, 0.0) == 7.0  # no ZeroDivisionError: the division is never evaluated
    assert f(1.0, 4.0) == 0.25
    with np.errstate(divide='ignore', invalid='ignore'):
        got = _divide.vector(7.0)(np.array([1.0, 1.0]), np.array([0.0, 4.0]))
    np.testing.assert_array_equal(got, [7.0, 0.25])


def test_a_kernel_without_three_arguments_to_sel_is_refused() -> None:
    @kernel
    def bad():  # noqa: ANN202
        def f(a):  # noqa: ANN001, ANN202
            return sel(a > 0.0, a)
        return f

    with pytest.raises(SyntaxError, match='three'):
        bad.scalar()


def _random_states(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    x1, x2 = rng.uniform(-0.03, 0.03, n), rng.uniform(-0.2, 0.2, n)
    x3 = np.where(rng.uniform(size=n) < 0.5, rng.uniform(-2e7, 2e7, n), rng.uniform(-1e6, 1e6, n))
    u = rng.uniform(-0.03, 0.03, n)
    u[:3] = 0.0
    return x1, x2, x3, u


@pytest.mark.parametrize('design', ['cascade', 'sigma', 'discrete'])
def test_each_law_is_the_same_on_floats_and_arrays(design: str) -> None:
    g = laws.CascadeGains(150.0, 2500.0, 8000.0)
    args = {'cascade': (laws.cascade_law, (P, g)),
            'sigma': (laws.sigma_law, (P, laws.sigma_from_gains(g))),
            'discrete': (laws.discrete_law, (P, (3.1e9, 2.2e7, 0.4), 1e-3))}[design]
    k, consts = args
    scalar, vector = k.scalar(*consts), k.vector(*consts)
    x1, x2, x3, _ = _random_states(200, 1)
    rng = np.random.default_rng(2)
    ref = tuple(float(v) for v in rng.normal(0.0, [0.01, 0.1, 1.0, 10.0]))
    amp, sign = rng.uniform(-150.0, 150.0, 200), np.where(rng.uniform(size=200) < 0.5, -1.0, 1.0)
    with np.errstate(all='ignore'):
        got = vector(x1, x2, x3, *ref, 0.0, amp, sign)
    for i in range(200):
        want = scalar(float(x1[i]), float(x2[i]), float(x3[i]), *ref, 0.0, float(amp[i]),
                      float(sign[i]))
        np.testing.assert_allclose([float(v[i]) for v in got], want, rtol=1e-12, atol=1e-300)


def test_the_plant_step_is_the_same_on_floats_and_arrays() -> None:
    integ = ETDIntegrator(P, 1e-4)
    scalar = integ.build(SCALAR, 10, 2.0 * math.pi * 3.0)
    vector = integ.build(VECTOR, 10, 2.0 * math.pi * 3.0)
    x1, x2, x3, u = _random_states(100, 3)
    with np.errstate(all='ignore'):
        got = vector(x1, x2, x3, u, 0.37, 0.0, 98.0)
    for i in range(100):
        want = scalar(float(x1[i]), float(x2[i]), float(x3[i]), float(u[i]), 0.37, 0.0, 98.0)
        np.testing.assert_allclose([float(v[i]) for v in got], want, rtol=1e-12)


def test_observer_and_flow_estimator_are_the_same_on_floats_and_arrays() -> None:
    n = 20
    x1, x2, x3, u = _random_states(n, 4)
    obs_v = LoadObserver(P, ObserverGains(), np.zeros(n), 1e-3, VECTOR)
    flow_v = FlowGainEstimator(P, 1e-3, 1.0, 20.0, 0.1, 0.05, VECTOR, n)
    scalars = [(LoadObserver(P, ObserverGains(), 0.0, 1e-3),
                FlowGainEstimator(P, 1e-3, 1.0, 20.0, 0.1, 0.05)) for _ in range(n)]
    rng = np.random.default_rng(5)
    for _ in range(30):
        dx = rng.normal(0.0, [1e-4, 1e-3, 1e4], size=(n, 3)).T
        x1, x2, x3 = x1 + dx[0], x2 + dx[1], x3 + dx[2]
        with np.errstate(all='ignore'):
            m_v, th_v = obs_v.update(x1, x2, x3), flow_v.update(x2, x3)
        flow_v.hold(u)
        for i, (obs, flow) in enumerate(scalars):
            assert obs.update(float(x1[i]), float(x2[i]), float(x3[i])) == pytest.approx(
                float(m_v[i]), rel=1e-12)
            assert flow.update(float(x2[i]), float(x3[i])) == pytest.approx(float(th_v[i]),
                                                                             rel=1e-12)
            flow.hold(float(u[i]))
