"""Issue 14: the valve-flow gain estimate on the position increment (``PositionFlowEstimator``).

The regression it solves is exact over the hold interval whatever the hydraulic mode does
(the velocity form of issue 7 is not, near 1 kHz); it converges to the velocity gain the
feed-forward needs, theta_p alpha / alpha_p, on plants with alpha x0.75 / x1.25 and k, b != 0;
the start-up noise of the first sample is taken out by the transient regressor psi; the band
of the 1 kHz design around a 1 kHz hydraulic mode is gone with it; the kernel gives the same
numbers on floats and arrays; and ``eha check`` carries the estimator's memory.

The closed-loop runs use the live loop's timing (``TIMING``: messages of M samples, deadline
d = delay_comp, horizon H), the one the README recommends.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from eha_control.analysis import offline
from eha_control.analysis.linear import closed_loop_jacobian, loop_size, spectral_radius
from eha_control.core.backend import VECTOR
from eha_control.core.controller import Controller, ControllerConfig
from eha_control.core.flow_adapt import (OUT_MAX, OUT_MIN, POS_P_MAX, FlowGainEstimator,
                                         PositionFlowEstimator)
from eha_control.core.model import EHAParams
from eha_control.params import config_path, controller_config, load_params, parse_override
from eha_sim.plant import LoadProfile, Plant, PlantConfig, SensorNoiseConfig

_P = EHAParams()
T = 1e-3
#: (samples per message M, deadline d = delay_comp, horizon H)
TIMING = (2, 2, 8)


def timing_sets(m: int, d: int, h: int) -> list[str]:
    return [f'eha_sim.samples_per_message={m}', f'eha_sim.command_delay={d}',
            f'eha_controller.delay_comp={d}', f'eha_controller.horizon={h}']


def params(*sets: str, case: int = 1, noise: bool = True, timing: tuple[int, int, int] = TIMING
           ) -> dict[str, dict[str, Any]]:
    p = load_params(config_path('eha.yaml'))
    for item in (f'eha_sim.load_case={case}', f'eha_sim.noise={str(noise).lower()}',
                 *timing_sets(*timing), *sets):
        parse_override(item, p)
    return p


def scaled(name: str, factor: float, node: str = 'eha_sim') -> str:
    return f'{node}.{name}={getattr(_P, name) * factor!r}'


def run(p: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
        duration: float = 2.0) -> tuple[offline.SimResult, Any]:
    made: list[Any] = []
    build = offline.make_controller

    def capture(values: dict[str, Any]) -> Any:
        made.append(build(values))
        return made[-1]

    monkeypatch.setattr(offline, 'make_controller', capture)
    return offline.simulate(p, duration, p['eha_sim']['command_delay']), made[0]


def _open_loop(plant_params: EHAParams, n: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the plant (fine ETDRK2, no noise) under a ZOH current: a 2 Hz sine with
    0.5 mA of white jitter (what the feedback of sensor noise puts on the command)."""
    plant = Plant(PlantConfig(params=plant_params, load=LoadProfile(98.0, 1),
                              noise=SensorNoiseConfig(enabled=False)))
    rng = np.random.default_rng(1)
    t = np.arange(n) * T
    u = 0.008 * np.sin(2 * np.pi * 2 * t) * (1 - np.exp(-20 * t)) + 5e-4 * rng.standard_normal(n)
    xs = [plant.x]
    for k in range(n - 1):
        plant.advance(float(u[k]))
        xs.append(plant.x)
    return np.array(xs), u


@pytest.mark.parametrize('plant', [
    {}, {'alpha': 1.2}, {'m': 0.84}, {'alpha': 0.7}, {'alpha': 1.25, 'k': 2e4, 'b': 300.0}])
def test_position_regression_is_exact_over_the_hold_interval(plant: dict[str, float]) -> None:
    """(x3_k - x3_{k-1}) + alpha (x1_k - x1_{k-1}) + beta T x3_avg = T q_m on the true plant to
    ~1e-3 of the flow at every hydraulic frequency; the trapezoid of the sampled velocity is
    off by 15-50 % per sample, and filtered it still misses 36-48 % of the flow with the mode
    at ~1 kHz (alpha x1.2: 1001 Hz, m x0.84: 997 Hz)."""
    pp = replace(_P.scaled(**{k: v for k, v in plant.items() if k in ('alpha', 'm')}),
                 k=plant.get('k', 0.0), b=plant.get('b', 0.0))
    x, u = _open_loop(pp)
    x1, x2, x3 = x.T
    x3a = 0.5 * (x3[1:] + x3[:-1])
    s = np.where(u[:-1] >= 0.0, 1.0, -1.0)
    q = T * pp.valve_gain * np.sqrt(pp.Ps - s * x3a) * u[:-1]
    position = (x3[1:] - x3[:-1]) + pp.alpha * (x1[1:] - x1[:-1]) + T * pp.beta * x3a
    velocity = (x3[1:] - x3[:-1]) + T * (pp.beta * x3a + pp.alpha * 0.5 * (x2[1:] + x2[:-1]))
    rq = math.sqrt(float(np.mean(q**2)))

    def rel(lhs: np.ndarray) -> float:
        return math.sqrt(float(np.mean((lhs - q) ** 2))) / rq

    assert rel(position) < 1e-2, rel(position)
    assert rel(velocity) > 5e-2
    near_1khz = abs(pp.hydraulic_frequency / (2 * math.pi) - 1000.0) < 10.0
    if near_1khz:
        assert rel(velocity) > 0.3
        # least squares through the estimator's filter: theta from each form
        decay = math.exp(-20.0 * T)

        def filt(v: np.ndarray) -> np.ndarray:
            out, acc = np.empty_like(v), 0.0
            for i, z in enumerate(v):
                acc = decay * acc + z
                out[i] = acc
            return out

        fq = filt(q)
        theta_pos = float(np.dot(filt(position), fq) / np.dot(fq, fq))
        theta_vel = float(np.dot(filt(velocity), fq) / np.dot(fq, fq))
        assert theta_pos == pytest.approx(1.0, abs=3e-3)
        assert abs(theta_vel - 1.0) > 0.05


def test_first_sample_noise_is_the_psi_regressor() -> None:
    """Exact synthetic data (x3 = 0, x1 = theta/alpha * integrated model flow) with the first
    position sample off by 80 um: theta_hat is within 2e-4 from 80 samples on all the same, and c
    takes the offset, -alpha * 80 um / scale (the first sample's error in every later Y_k is
    -e^{-lambda T (k-1)} alpha n1_0, the regressor psi)."""
    est = PositionFlowEstimator(_P, T, 1.0, 20.0, 0.1, 0.05)
    theta, x1, offset = 0.8, 0.0, 80e-6
    rng = np.random.default_rng(3)
    est.update(x1 + offset, 0.0, 0.0)
    for k in range(1, 200):
        u = 0.004 + 0.002 * rng.standard_normal()
        est.hold(u)
        x1 += theta * T * _P.valve_gain * math.sqrt(_P.Ps) * u / _P.alpha
        th = est.update(x1, 0.0, 0.0)
        if k >= 80:  # small flows count little (POS_EXC_SQ): Phi / scale ~ 0.06 by then
            assert th == pytest.approx(theta, abs=2e-4), k
    assert th == pytest.approx(theta, abs=5e-5)
    assert est.c == pytest.approx(-_P.alpha * offset / est.scale, rel=1e-2)


def test_kernel_on_arrays_is_the_scalar_estimator() -> None:
    """The batch (``eha robust``) runs the same kernel: three runs on arrays equal three
    scalar estimators sample for sample, the clip of the output included."""
    rng = np.random.default_rng(7)
    n, thetas = 300, np.array([0.45, 1.0, 2.3])  # below OUT_MIN, inside, above OUT_MAX
    vec = PositionFlowEstimator(_P, T, 1.0, 20.0, 0.1, 0.05, VECTOR, 3)
    sca = [PositionFlowEstimator(_P, T, 1.0, 20.0, 0.1, 0.05) for _ in range(3)]
    x1 = np.zeros(3)
    for _ in range(n):
        u = 0.004 + 0.002 * rng.standard_normal(3)
        y1 = x1 + 35e-6 * rng.standard_normal(3)
        y3 = 1.5e4 * rng.standard_normal(3)
        got = vec.step(u, y1, 0.0, y3)
        for i, est in enumerate(sca):
            assert est.step(float(u[i]), float(y1[i]), 0.0, float(y3[i])) == pytest.approx(
                float(got[i]), rel=1e-12, abs=1e-15)
        x1 = x1 + thetas * T * _P.valve_gain * math.sqrt(_P.Ps) * u / _P.alpha
    for i, est in enumerate(sca):
        np.testing.assert_allclose([float(v[i]) for v in vec.state], est.state, rtol=1e-12,
                                   atol=1e-15)
    assert got[0] == OUT_MIN and got[2] == OUT_MAX and OUT_MIN < got[1] < OUT_MAX
    assert vec.theta[0] < OUT_MIN and vec.theta[2] > OUT_MAX  # the state is not clipped there


@pytest.mark.parametrize('factor', [0.75, 1.25])
def test_theta_converges_to_the_velocity_gain_with_k_and_b(
        factor: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """Plant alpha x0.75 / x1.25, a load spring and damping in plant and model (k = 2e4 N/m,
    b = 300 N s/m): theta_hat -> theta_p alpha / alpha_p = 1 / factor (the plant's valve is
    the model's), to 0.2 % noise free and 1 % with noise, and the run tracks."""
    kb = ['eha_sim.k=20000.0', 'eha_controller.k=20000.0', 'eha_sim.b=300.0',
          'eha_controller.b=300.0', scaled('alpha', factor)]
    res, ctrl = run(params(*kb, noise=False), monkeypatch)
    assert ctrl.theta_hat == pytest.approx(1.0 / factor, rel=2e-3)
    assert res.metrics['stable'] and res.metrics['rms_e1_m'] <= 5e-6, res.metrics
    res, ctrl = run(params(*kb), monkeypatch)
    assert ctrl.theta_hat == pytest.approx(1.0 / factor, rel=1e-2)
    assert res.metrics['stable'] and res.metrics['rms_e1_m'] <= 10e-6, res.metrics


def test_valve_and_stiffness_errors_multiply(monkeypatch: pytest.MonkeyPatch) -> None:
    """gamma x0.8 and alpha x1.25 together: theta_hat -> 0.8 / 1.25 = 0.64."""
    res, ctrl = run(params(scaled('gamma', 0.8), scaled('alpha', 1.25), noise=False),
                    monkeypatch)
    assert ctrl.theta_hat == pytest.approx(0.64, rel=3e-3)
    assert res.metrics['stable'] and res.metrics['rms_e1_m'] <= 15e-6, res.metrics


@pytest.mark.parametrize('setting', [('alpha', 1.19), ('alpha', 1.2), ('m', 0.84)])
def test_no_band_around_a_1khz_mode(setting: tuple[str, float],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The issue's worst points (mode at 992-1001 Hz): <= 15 um with the position regression;
    the velocity regression on the same plant and noise is >= 50 um."""
    name, factor = setting
    res, _ = run(params(scaled(name, factor)), monkeypatch)
    assert res.metrics['stable'] and res.metrics['rms_e1_m'] <= 15e-6, res.metrics
    old, _ = run(params(scaled(name, factor), 'eha_controller.flow_adapt_regression=velocity'),
                 monkeypatch)
    assert old.metrics['rms_e1_m'] >= 50e-6, old.metrics


def test_model_matching_plant_tracks_without_estimator() -> None:
    """Where the band came from: with the controller's model equal to the plant's (alpha x1.2
    in both) the keep_mode loop tracks to ~4 um without any estimator; the issue-7 velocity
    regression on top of it makes it ~120 um."""
    both = [scaled('alpha', 1.2), scaled('alpha', 1.2, 'eha_controller')]
    one = (1, 1, 1)
    off = offline.simulate(params(*both, 'eha_controller.flow_adapt=false', timing=one), 2.0, 1)
    vel = offline.simulate(params(*both, 'eha_controller.flow_adapt_regression=velocity',
                                  timing=one), 2.0, 1)
    assert off.metrics['rms_e1_m'] <= 6e-6, off.metrics
    assert vel.metrics['rms_e1_m'] >= 60e-6, vel.metrics


def test_default_position_config_velocity_and_paper_off() -> None:
    """The schema's default (the shipped design) is the position regression; a bare
    ``ControllerConfig`` and the paper's file are issue 7's velocity form (and the paper has
    no estimator at all)."""
    assert ControllerConfig().flow_adapt_regression == 'velocity'
    eha = controller_config(load_params(config_path('eha.yaml'))['eha_controller'])
    assert eha.flow_adapt and eha.flow_adapt_regression == 'position'
    assert isinstance(Controller(eha).flow, PositionFlowEstimator)
    vel = controller_config(params('eha_controller.flow_adapt_regression=velocity')
                            ['eha_controller'])
    assert isinstance(Controller(vel).flow, FlowGainEstimator)
    paper = controller_config(load_params(config_path('paper.yaml'))['eha_controller'])
    assert not paper.flow_adapt and paper.flow_adapt_regression == 'velocity'
    with pytest.raises(ValueError, match='flow_adapt_regression'):
        Controller(replace(eha, flow_adapt_regression='acceleration'))


@pytest.mark.parametrize('plant', [None, {'alpha': 1.2}, {'m': 0.84}])
def test_check_linearises_the_position_estimator(plant: dict[str, float] | None) -> None:
    """eha check's map carries the 11 estimator states; at rest they only leak back (the
    loop's eigenvalues are those without the estimator), and the radius stays < 1 with the
    mode at ~1 kHz."""
    on = params()
    off = params('eha_controller.flow_adapt=false')
    m, d, _ = TIMING
    jac_on, jac_off = closed_loop_jacobian(on, d, plant), closed_loop_jacobian(off, d, plant)
    n_est = len(Controller(controller_config(on['eha_controller'])).estimator_state)
    assert n_est == 11 and jac_on.shape[0] == jac_off.shape[0] + n_est
    # plant, the device's currents, the controller's plan memory, the filter
    assert jac_off.shape[0] == loop_size(off, d) == 3 + (m + d - 1) + (m + d) + 1
    ev_on = np.linalg.eigvals(jac_on)
    for z in np.linalg.eigvals(jac_off):
        if abs(z) > 1e-2:  # the delay line's zeros are a Jordan block: ~1e-3 of scatter
            assert np.min(np.abs(ev_on - z)) < 1e-6
    assert spectral_radius(jac_off) < spectral_radius(jac_on) < 1.0


def test_covariance_starts_and_stays_capped() -> None:
    est = PositionFlowEstimator(_P, T, 1.0, 20.0, 0.1, 0.05)
    theta, _c, _y, _phi, p11, _p12, p22, _x1, _x3, _u, psi = est.state
    assert p11 == p22 == POS_P_MAX and psi * est.decay == pytest.approx(1.0) and theta == 1.0
    est.update(0.0, 0.0, 0.0)
    for _ in range(50):  # standing still: nothing to learn, P decays, theta stays 1
        est.hold(0.0)
        assert est.update(0.0, 0.0, 0.0) == 1.0
    assert est.state[4] <= POS_P_MAX and est.theta == 1.0
