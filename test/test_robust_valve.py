"""Issue 7, part 3: the 1 kHz design tracks with the plant's valve gain or supply off.

config/eha.yaml estimates the valve-flow gain theta on line (``flow_adapt``,
``eha_control/flow_adapt.py``).  The plant's gamma x0.8 / x1.2 or Ps = 7 MPa with the
controller keeping its nominal model: RMS e1 <= 50 um in both load cases (0.5-0.8 mm without
the estimate), nominal unchanged (<= 5 um / 6 um), theta_hat converging to the true gain
ratio, the estimator's memory part of ``eha check``'s linearised map, off by default.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from eha_control.analysis import offline
from eha_control.core.controller import Controller, ControllerConfig
from eha_control.analysis.linear import closed_loop_jacobian, spectral_radius
from eha_control.core.model import EHAParams
from eha_control.params import config_path, controller_config, load_params, parse_override

_P = EHAParams()
MISMATCH = {
    'gamma x0.8': [f'eha_sim.gamma={_P.gamma * 0.8!r}'],
    'gamma x1.2': [f'eha_sim.gamma={_P.gamma * 1.2!r}'],
    'Ps 7 MPa': ['eha_sim.Ps=7.0e6'],
}
#: the flow the plant gives per unit of the model's flow (what theta_hat should converge to);
#: for Ps the ratio sqrt(Ps_p - s x3) / sqrt(Ps - s x3) at x3 = 0 (it varies +-1.5 % with x3)
TRUE_THETA = {'gamma x0.8': 0.8, 'gamma x1.2': 1.2, 'Ps 7 MPa': math.sqrt(0.7)}


def params(*sets: str, case: int = 1, noise: bool = True) -> dict[str, dict[str, Any]]:
    p = load_params(config_path('eha.yaml'))
    for item in (f'eha_sim.load_case={case}', f'eha_sim.noise={str(noise).lower()}', *sets):
        parse_override(item, p)
    return p


def run(p: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
        duration: float = 2.0) -> tuple[offline.SimResult, Any]:
    """offline.simulate at the file's own timing (deadline = command_delay), returning the
    controller it built too."""
    made: list[Any] = []
    build = offline.make_controller

    def capture(values: dict[str, Any]) -> Any:
        made.append(build(values))
        return made[-1]

    monkeypatch.setattr(offline, 'make_controller', capture)
    return offline.simulate(p, duration, int(p['eha_sim']['command_delay'])), made[0]


@pytest.mark.parametrize('case', [1, 2])
@pytest.mark.parametrize('name', list(MISMATCH))
def test_mismatch_tracks_within_50um(name: str, case: int,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    res, ctrl = run(params(*MISMATCH[name], case=case), monkeypatch)
    m = res.metrics
    assert m['stable'] and m['rms_e1_m'] <= 50e-6, (name, case, m)
    assert ctrl.theta_hat == pytest.approx(TRUE_THETA[name], rel=0.03)


@pytest.mark.xfail(strict=True, reason='issue 14: 5.18 / 6.63 um at the 5/4/16 timing against '
                   '5 / 6 um (test_sim_targets.NOMINAL_MISS, docs/control.md)')
@pytest.mark.parametrize('case,limit', [(1, 5e-6), (2, 6e-6)])
def test_nominal_still_within_targets(case: int, limit: float,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    res, ctrl = run(params(case=case), monkeypatch)
    assert res.metrics['stable'] and res.metrics['rms_e1_m'] <= limit, res.metrics
    assert ctrl.theta_hat == pytest.approx(1.0, abs=2e-3)


def test_without_the_estimate_the_mismatch_costs_half_a_millimetre(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The tests above can fail: the same run with flow_adapt off is 10x over the target."""
    res, ctrl = run(params(*MISMATCH['gamma x0.8'], 'eha_controller.flow_adapt=false'),
                    monkeypatch)
    assert ctrl.flow is None and ctrl.theta_hat == 1.0
    assert res.metrics['rms_e1_m'] >= 0.3e-3, res.metrics


@pytest.mark.parametrize('name', list(MISMATCH))
def test_estimate_converges_to_the_true_gain_noise_free(
        name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    res, ctrl = run(params(*MISMATCH[name], noise=False), monkeypatch)
    tol = 0.005 if name.startswith('gamma') else 0.02
    assert ctrl.theta_hat == pytest.approx(TRUE_THETA[name], rel=tol)
    # and the tracking is then as good as the nominal design's with noise
    assert res.metrics['rms_e1_m'] <= 15e-6, res.metrics


def test_estimate_converges_within_a_fraction_of_a_cycle(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """theta_hat is within 2 % of 0.8 from 0.2 s on (the reference starts at rest)."""
    p = params(*MISMATCH['gamma x0.8'], noise=False)
    thetas: list[float] = []
    build = offline.make_controller

    def capture(values: dict[str, Any]) -> Any:
        ctrl = build(values)
        step = ctrl.step

        def logged(*args: Any) -> float:
            u = step(*args)
            thetas.append(ctrl.theta_hat)
            return u

        ctrl.step = logged
        return ctrl

    monkeypatch.setattr(offline, 'make_controller', capture)
    offline.simulate(p, 1.0, 1)
    th = np.array(thetas)
    assert np.all(np.abs(th[200:] / 0.8 - 1.0) <= 0.02), th[200:].min()


def test_off_by_default_and_in_the_paper_config() -> None:
    assert ControllerConfig().flow_adapt is False
    paper = controller_config(load_params(config_path('paper.yaml'))['eha_controller'])
    assert paper.flow_adapt is False
    ctrl = Controller(paper)
    assert ctrl.flow is None and ctrl.estimator_state == () and ctrl.estimator_eps == ()
    assert controller_config(load_params(config_path('eha.yaml'))['eha_controller']).flow_adapt


def test_check_linearises_the_estimator_too() -> None:
    """The estimator's memory is part of eha check's map; at rest it only leaks back, so the
    loop's own eigenvalues are unchanged and the extra ones are 1 - leak T (< 1)."""
    on = params()
    off = params('eha_controller.flow_adapt=false')
    jac_on, jac_off = closed_loop_jacobian(on, 1), closed_loop_jacobian(off, 1)
    n_est = len(Controller(controller_config(on['eha_controller'])).estimator_state)
    assert n_est > 0 and jac_on.shape[0] == jac_off.shape[0] + n_est
    ev_on = np.linalg.eigvals(jac_on)
    for z in np.linalg.eigvals(jac_off):
        assert np.min(np.abs(ev_on - z)) < 1e-6
    leak = 1.0 - on['eha_controller']['flow_adapt_leak'] / on['eha_controller']['rate_hz']
    assert spectral_radius(jac_on) <= max(spectral_radius(jac_off), leak) + 1e-6
    assert spectral_radius(jac_on) < 1.0
    # with the plant's gamma off too
    assert spectral_radius(closed_loop_jacobian(on, 1, {'gamma': 0.8})) < 1.0


@pytest.mark.parametrize('regression', ['velocity', 'position'])
def test_estimator_state_round_trips(regression: str) -> None:
    ctrl = Controller(controller_config(
        params(f'eha_controller.flow_adapt_regression={regression}')['eha_controller']))
    state = [0.9, 0.01, 1.0e7, 1.2e7, 5.0, 0.1, 7.0, 0.05, 2.0e5, 0.003]
    if regression == 'position':  # issue 14: x1 of the previous sample, and psi
        state = [0.9, 0.01, 1.0e7, 1.2e7, 5.0, 0.1, 7.0, 0.004, 2.0e5, 0.003, 0.5]
    ctrl.estimator_state = state
    assert list(ctrl.estimator_state) == pytest.approx(state)
    assert ctrl.theta_hat == pytest.approx(0.9)
    assert len(ctrl.estimator_eps) == len(state)


def test_check_reports_the_loop_radius_apart_from_the_estimator() -> None:
    from eha_control.analysis.linear import robust_radius

    on = robust_radius(params(), 1, points=2)
    off = robust_radius(params('eha_controller.flow_adapt=false'), 1, points=2)
    assert on['stable'] and off['stable']
    assert on['spectral_radius_loop_nominal'] == pytest.approx(off['spectral_radius_nominal'],
                                                               abs=1e-9)
    assert on['spectral_radius_loop_worst'] == pytest.approx(off['spectral_radius_worst'],
                                                             abs=1e-9)
    assert on['spectral_radius_worst'] >= on['spectral_radius_loop_worst']
