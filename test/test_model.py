"""Plant model and integrator: ETDRK2 against RK4, the matrix exponential, step convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eha_control.core.model import EHAParams, ETDIntegrator, expm, linear_matrix, rhs, rk4_step
from eha_control.analysis.offline import simulate
from eha_control.params import config_path, load_params, parse_override


def test_expm_matches_eigendecomposition() -> None:
    lin = linear_matrix(EHAParams(k=1e4, b=50.0)) * 1e-3
    w, v = np.linalg.eig(lin)
    ref = (v @ np.diag(np.exp(w)) @ np.linalg.inv(v)).real
    # relative to each row's size (the rows span 1e-12 .. 1e7: the model is badly scaled)
    err = np.abs(expm(lin) - ref) / np.abs(ref).max(axis=1, keepdims=True)
    assert np.max(err) < 1e-7


def test_etd_matches_fine_rk4_with_second_order_convergence() -> None:
    """1 ms of ETDRK2 vs classical RK4 at 0.5 us, k, b != 0 and a load: error ~ h^2."""
    p = EHAParams(k=3e4, b=80.0)
    mL, u = 98.0, 0.004

    def tau(_t: float, x1: float) -> float:
        return mL * math.sin(p.d * x1)

    x0 = np.array([0.01, 0.05, 2e5])
    ref = x0.copy()
    h = 5e-7
    for i in range(2000):
        ref = rk4_step(lambda t, s: rhs(t, s, u, p, tau(t, s[0])), i * h, ref, h)
    errs = []
    for step in (1e-4, 5e-5, 1e-5):
        etd = ETDIntegrator(p, step)
        x = tuple(x0)
        for i in range(int(round(1e-3 / step))):
            x = etd.step(*x, u, 0.0, mL)  # tau_L = mL sin(d x1)
        errs.append(np.max(np.abs((np.array(x) - ref) / np.abs(ref))))
    assert errs[0] < 2e-3  # the default step: 0.1 % over one sample
    assert 3.0 < errs[0] / errs[1] < 5.0  # second order
    assert errs[2] < 2e-5


def test_orifice_root_is_clamped() -> None:
    """Load pressure at the supply: the root is 0, never a NaN."""
    p = EHAParams()
    etd = ETDIntegrator(p, 1e-4)
    x = etd.step(0.0, 0.0, 2 * p.Ps, 0.01)
    assert all(math.isfinite(v) for v in x)


def test_halving_the_step_moves_rms_e1_by_less_than_1_percent() -> None:
    """The default max_step is converged (noise on: noise is drawn per sample, not per step)."""
    rms = []
    for step in ('1.0e-4', '5.0e-5'):
        params = load_params(config_path('eha.yaml'))
        parse_override(f'eha_sim.max_step={step}', params)
        rms.append(simulate(params, 2.0, 1).metrics['rms_e1_m'])
    assert abs(rms[1] - rms[0]) < 0.01 * rms[1], rms


def test_scaled_rejects_unknown_names() -> None:
    with pytest.raises(KeyError, match='unknown EHA parameter'):
        EHAParams().scaled(gama=1.1)
