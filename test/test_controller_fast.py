"""The hot-path copies equal the reference code to the bit (issue 6, ``eha bench``).

``Controller._discrete_law`` is ``discrete_law`` with its constants looked up once, and
``ETDIntegrator.step_sine_load`` is ``ETDIntegrator.step`` with tau_L = mL sin(d x1) written
in; a change to one and not the other fails here."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from eha_control import params as P
from eha_control.core.controller import Controller, LawOutput, discrete_law
from eha_control.core.model import EHAParams, ETDIntegrator


def _controller(**changes: object) -> Controller:
    values = P.load_params(P.config_path('eha.yaml'))['eha_controller']
    return Controller(replace(P.controller_config(values), **changes))


@pytest.mark.parametrize('seed', range(3))
def test_discrete_law_copy_is_bit_identical(seed: int) -> None:
    ctrl = _controller()
    rng = np.random.default_rng(seed)
    for _ in range(200):
        x1, x2 = rng.uniform(-0.03, 0.03), rng.uniform(-0.2, 0.2)
        x3 = rng.choice([rng.uniform(-2e7, 2e7), rng.uniform(-1e6, 1e6)])
        ref = tuple(float(v) for v in rng.normal(0.0, [0.01, 0.1, 1.0, 10.0]))
        ctrl.mL_hat = float(rng.uniform(-200.0, 200.0))
        s = float(rng.choice([-1.0, 1.0]))
        want = discrete_law(ctrl.cfg.model, ctrl.K, ctrl.dt, x1, x2, x3, ref, ctrl.mL_hat, s,
                            LawOutput())
        got = ctrl._discrete_law(x1, x2, x3, ref, s)  # noqa: SLF001
        assert vars(got) == vars(want)


@pytest.mark.parametrize('u', [0.02, -0.013, 0.0])
def test_step_sine_load_equals_step(u: float) -> None:
    p = EHAParams(k=2e4, b=60.0)
    integ = ETDIntegrator(p, 1e-3)
    rng = np.random.default_rng(5)
    for _ in range(100):
        x = (rng.uniform(-0.03, 0.03), rng.uniform(-0.2, 0.2), rng.uniform(-1.2e7, 1.2e7))
        mL, d = float(rng.uniform(-150.0, 150.0)), p.d

        def tau(_t: float, q1: float, mL: float = mL) -> float:
            return mL * math.sin(d * q1)

        assert integ.step_sine_load(*x, u, mL, d) == integ.step(0.0, *x, u, tau)


@pytest.mark.parametrize('delay_comp', [1, 2])
def test_step_prediction_equals_predict(delay_comp: int) -> None:
    from collections import deque

    ctrl = _controller(delay_comp=delay_comp)
    rng = np.random.default_rng(7)
    for k in range(300):
        y = (rng.uniform(-0.02, 0.02), rng.uniform(-0.1, 0.1), rng.uniform(-1e6, 1e6))
        in_flight = deque(ctrl.pending)
        ctrl.step(k * 1e-3, *y, (0.01, 0.0, 0.0, 0.0))
        after, ctrl.pending = ctrl.pending, in_flight  # mL_hat, theta_hat: as step used them
        assert ctrl.predicted == ctrl.predict(k * 1e-3, *y)
        ctrl.pending = after
