"""Issue 14: the low-pass on the discrete design's state feedback (``feedback_filter``).

keep_mode feeds back K (x - xd) with K orthogonal to the *model's* hydraulic mode: K x is
alpha_model x1 + x3 (times a gain), which is mode-free for any m but not for a plant with
another alpha, whose mode-free combination is alpha_p x1 + x3.  What is left,
(1 - alpha/alpha_p) x3_ring, is delayed pressure feedback on the plant's mode with a phase
set by the prediction over the delay through the wrong mode; at alpha x0.7 (765 Hz, aliased
to 235 Hz) and 6 samples it undamps the mode with one sample per message: ``eha check
--sweep alpha=...`` finds a radius of 1.0001.  A first-order low-pass at 600 rad/s on
K (x - xd) makes the feedback blind above ~100 Hz of aliased frequency, at 2 degrees of lag at
the 20 rad/s rigid-body pole.

With horizons, the filter advances along the planned samples and is carried from one plan to
the next by sample index: a plan starting at sample j starts from the state the previous
plan had at j - 1 (the samples up to j - 1 ran on that plan's currents).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from eha_control.analysis.linear import (closed_loop_jacobian, loop_size, spectral_radius,
                                         sweep_radius)
from eha_control.analysis.loop import LoopTiming, ScalarPlant, run_loop
from eha_control.analysis.robust import parse_sweep
from eha_control.core.backend import VECTOR
from eha_control.core.controller import Controller, ControllerConfig
from eha_control.core.laws import discrete_law
from eha_control.core.model import EHAParams
from eha_control.params import config_path, controller_config, load_params, parse_override
from eha_control.params import reference_from
from eha_sim.config import plant_config
from eha_sim.horizon import HorizonBuffer
from eha_sim.plant import Plant

_P = EHAParams()


def params(timing: tuple[int, int, int], *sets: str) -> dict[str, dict[str, Any]]:
    m, d, h = timing
    p = load_params(config_path('eha.yaml'))
    for item in (f'eha_sim.samples_per_message={m}', f'eha_sim.command_delay={d}',
                 f'eha_controller.delay_comp={d}', f'eha_controller.horizon={h}', *sets):
        parse_override(item, p)
    return p


def loop_radius(p: dict[str, dict[str, Any]], delay: int, alpha: float) -> float:
    jac = closed_loop_jacobian(p, delay, {'alpha': alpha})
    n_loop = loop_size(p, delay)
    return spectral_radius(jac[:n_loop, :n_loop])


@pytest.mark.parametrize('alpha', [0.7, 0.705, 0.71])
def test_filter_keeps_the_aliased_mode_damped(alpha: float) -> None:
    """6 samples of delay, one sample per message: without the filter the loop's radius is
    > 1, with it < 0.9995 (the mode's own damping, beta, gives 0.99893)."""
    off = loop_radius(params((1, 6, 1), 'eha_controller.feedback_filter=0.0'), 6, alpha)
    on = loop_radius(params((1, 6, 1)), 6, alpha)
    assert off > 1.0 > 0.9995 > on, (off, on)


@pytest.mark.parametrize('timing', [(1, 1, 1), (1, 2, 1), (1, 3, 1), (1, 4, 1), (1, 5, 1),
                                    (1, 6, 1), (1, 7, 1), (1, 8, 1), (2, 2, 8), (4, 3, 12),
                                    (5, 3, 12), (5, 4, 16)])
def test_check_stable_along_alpha_and_m(timing: tuple[int, int, int]) -> None:
    """eha check's 1-D grids (coarse here; the README has the 0.005 grids), the M-sample map,
    at every delay and the live loop's timings; the loop's own radius per sample stays below
    the estimator's leak (0.9999 per sample)."""
    m, d, _ = timing
    grids = [parse_sweep('alpha=0.7:1.3:0.1'), parse_sweep('m=0.7:1.3:0.3')]
    res = sweep_radius(params(timing), d, grids)
    assert res['stable'], res['spectral_radius_worst']
    assert res['samples_per_message'] == m
    for e in res['sweeps']:
        assert e['loop_worst']['spectral_radius'] ** (1.0 / m) < 0.9995, e['loop_worst']


def test_rest_with_the_mode_undamped_rings() -> None:
    """alpha x0.7 standing still for 8 s, 6 samples of delay, one sample per message (a device
    that keeps 8 horizons): without the filter the sensor noise rings the undamped mode up to
    ~200 kPa in the samples; with it ~45 kPa."""
    ring = {}
    for w in (0.0, 600.0):
        p = params((1, 6, 1), f'eha_sim.alpha={_P.alpha * 0.7!r}',
                   'eha_reference.profile=constant', f'eha_controller.feedback_filter={w}')
        cc = controller_config(p['eha_controller'])
        pc = plant_config(p['eha_sim'])
        plant = Plant(pc)
        x3 = []
        run_loop(ScalarPlant(plant), Controller(cc), reference_from(p['eha_reference']),
                 LoopTiming.from_params(p), 8001, (pc.params.A, cc.model.A),
                 lambda *_: x3.append(plant.x[2]), HorizonBuffer(6, 1, keep=8))
        ring[w] = float(np.std(x3[4000:]))
    assert ring[0.0] > 150e3 > 80e3 > ring[600.0], ring


def _fb(cfg: ControllerConfig, x: tuple[float, float, float],
        ref: tuple[float, float, float, float], mL: float) -> float:
    """K (x - xd) of the discrete law, from its unfiltered bracket."""
    plain = discrete_law(cfg.model, cfg.discrete_gain(), cfg.dt)
    zero_k = discrete_law(cfg.model, (0.0, 0.0, 0.0), cfg.dt)
    return zero_k(*x, *ref, 0.0, mL, 1.0)[1] - plain(*x, *ref, 0.0, mL, 1.0)[1]


def test_filtered_law() -> None:
    """One sample by hand: fbf = g fbf_prev + (1 - g) K (x - xd), the bracket carries fbf in
    place of K (x - xd), the current is bracket / (gamma kv sqrt(Ps - s x3)) / theta_hat."""
    cfg = controller_config(params((1, 1, 1))['eha_controller'])
    ctrl = Controller(cfg)
    g = math.exp(-cfg.feedback_filter * 1e-3)
    assert cfg.feedback_filter == 600.0 and cfg.filter_gain == pytest.approx(g)
    ref = (0.002, 0.05, 0.4, -2.0)
    ctrl.filter_memory = {0: 3.0e6}  # the plan for sample 1 starts from sample 0's state
    ctrl.assume_sign(0, 1.0)
    ctrl.step(0.0, 0.0021, 0.049, 2.0e5, ref)
    plain = Controller(replace(cfg, feedback_filter=0.0))
    plain.step(0.0, 0.0021, 0.049, 2.0e5, ref)
    fb = _fb(cfg, ctrl.predicted, ref, ctrl.mL_hat)
    fbf = g * 3.0e6 + (1.0 - g) * fb
    assert ctrl.predicted == plain.predicted
    assert ctrl.filter_memory == {1: pytest.approx(fbf, rel=1e-12)}
    assert ctrl.out.feedback == pytest.approx(fbf, rel=1e-12)
    assert ctrl.out.bracket == pytest.approx(plain.out.bracket + fb - fbf, rel=1e-12)
    div = cfg.model.valve_gain * math.sqrt(cfg.model.Ps - ctrl.predicted[2])
    assert ctrl.out.u == pytest.approx(ctrl.out.bracket / div, rel=1e-12)
    assert ctrl.u_prev == pytest.approx(ctrl.out.u / ctrl.theta_hat, rel=1e-12)


def test_one_sample_horizons_are_a_first_order_filter_per_sample() -> None:
    """M = H = 1: the filter's state after each plan is g state + (1 - g) fb of that plan,
    sample after sample (the old per-sample filter)."""
    cfg = controller_config(params((1, 1, 1))['eha_controller'])
    ctrl = Controller(cfg)
    g = cfg.filter_gain
    rng = np.random.default_rng(2)
    state = 0.0
    for k in range(30):
        ref = (0.001 * k, 0.02, 0.3, -1.0)
        ctrl.step(k * 1e-3, *(rng.standard_normal(3) * (1e-5, 1e-3, 1e4)), ref)
        fb = _fb(cfg, ctrl.predicted, ref, ctrl.mL_hat)
        state = g * state + (1.0 - g) * fb
        assert ctrl.filter_memory == {k + 1: pytest.approx(state, rel=1e-9, abs=1e-3)}


def _run_messages(ctrl: Controller, m: int, h: int, messages: int,
                  seed: int = 4) -> list[tuple[int, dict[int, float], list[tuple[float, ...]]]]:
    """Feed ``messages`` messages of ``m`` samples, plan ``h`` after each; per plan: its
    first sample, the filter memory before it and the (state, ref) of each law call."""
    rng = np.random.default_rng(seed)
    calls: list[tuple[float, ...]] = []
    law = ctrl._law  # noqa: SLF001 - spy on the law kernel the plan calls

    def spy(*args: Any) -> Any:
        calls.append(args)
        return law(*args)

    ctrl._law = spy  # noqa: SLF001
    out = []
    for _ in range(messages):
        for _ in range(m):
            ctrl.observe(*(rng.standard_normal(3) * (1e-5, 1e-3, 1e4)), accel=0.0)
        before = dict(ctrl.filter_memory)
        calls.clear()
        first = ctrl.first_planned()
        ctrl.plan([(1e-3 * i, 0.02, 0.3, -1.0) for i in range(h)])
        out.append((first, before, list(calls)))
    return out


@pytest.mark.parametrize('timing', [(5, 4, 16), (2, 2, 8), (4, 3, 12)])
def test_filter_along_a_horizon_and_from_plan_to_plan(timing: tuple[int, int, int]) -> None:
    """Inside a horizon every law call gets the state the call before returned (the filter
    advances sample by sample with the predicted states); a plan starting at sample j starts
    from the state the previous plan had for j - 1 (M samples into it), the first plan from 0;
    the memory keeps the newest plan's H states."""
    m, d, h = timing
    cfg = controller_config(params(timing)['eha_controller'])
    plans = _run_messages(Controller(cfg), m, h, 6)
    for n, (first, before, calls) in enumerate(plans):
        assert len(calls) == h
        start = calls[0][-1]
        if n == 0:
            assert first == m - 1 + d and before == {} and start == 0.0
        else:
            prev_first = plans[n - 1][0]
            assert first == prev_first + m and sorted(before) == list(range(prev_first,
                                                                            prev_first + h))
            assert start == before[first - 1]
        ctrl_states = [c[-1] for c in calls[1:]]
        law = discrete_law(cfg.model, cfg.discrete_gain(), cfg.dt, cfg.filter_gain)
        assert ctrl_states == [law(*c)[7] for c in calls[:-1]]


def test_after_lost_plans_the_newest_state_is_held() -> None:
    """Messages observed without a plan (no reference in time): the next plan starts where no
    plan covered its sample before; it starts from the newest planned state."""
    cfg = controller_config(params((2, 2, 2))['eha_controller'])
    ctrl = Controller(cfg)
    plans = _run_messages(ctrl, 2, 2, 3)
    held = ctrl.filter_memory[max(ctrl.filter_memory)]
    for _ in range(4):  # two messages observed, none answered
        ctrl.observe(1e-6, 0.0, 0.0, accel=0.0)
    assert ctrl.first_planned() - 1 not in ctrl.filter_memory
    again = _run_messages(ctrl, 2, 2, 1)
    assert plans and again[0][2][0][-1] == held


def test_batch_runs_the_same_filter() -> None:
    """``Controller(cfg, VECTOR, n)`` (eha robust's batch): its filter memory and currents are
    the scalar controller's, column by column."""
    cfg = controller_config(params((5, 4, 16))['eha_controller'])
    rng = np.random.default_rng(9)
    ys = rng.standard_normal((20, 3, 3)) * np.array([1e-5, 1e-3, 1e4])[None, :, None]
    vec = Controller(cfg, VECTOR, 3)
    scal = [Controller(cfg) for _ in range(3)]
    refs = [(1e-3 * i, 0.02, 0.3, -1.0) for i in range(16)]
    for k in range(20):
        vec.observe(*ys[k], accel=0.2)
        for i, c in enumerate(scal):
            c.observe(*(float(v) for v in ys[k, :, i]), accel=0.2)
        if k % 5 == 4:
            uv = vec.plan(refs)
            for i, c in enumerate(scal):
                us = c.plan(refs)
                np.testing.assert_allclose([float(u[i]) for u in uv], us, rtol=1e-12, atol=1e-15)
                assert sorted(c.filter_memory) == sorted(vec.filter_memory)
                for j, v in c.filter_memory.items():
                    assert float(vec.filter_memory[j][i]) == pytest.approx(v, rel=1e-12)


def test_numerator_sign_follows_the_filtered_bracket() -> None:
    """sign_mode: numerator takes sgn(u) from the bracket actually divided: with a large
    filter state the filtered bracket is negative where the plain one is positive."""
    cfg = controller_config(params((1, 1, 1), 'eha_controller.sign_mode=numerator')
                            ['eha_controller'])
    ctrl = Controller(cfg)
    ref = (0.0, 0.0, 0.0, 0.0)
    ctrl.filter_memory = {0: 1.0e9}  # K (x - xd) remembered large: the filtered flow is < 0
    u = ctrl.step(0.0, 0.0, 0.0, -1.0e6, ref)
    assert ctrl.out.bracket < 0.0 and u < 0.0
    root = math.sqrt(cfg.model.Ps + ctrl.predicted[2])  # sgn(u) = -1: sqrt(Ps + x3)
    assert ctrl.out.u == pytest.approx(ctrl.out.bracket / (cfg.model.valve_gain * root),
                                       rel=1e-12)
    plain = Controller(replace(cfg, feedback_filter=0.0))
    assert plain.step(0.0, 0.0, 0.0, -1.0e6, ref) > 0.0 and plain.out.bracket > 0.0


def test_on_by_default_off_in_a_bare_config_and_only_in_the_discrete_design() -> None:
    assert ControllerConfig().feedback_filter == 0.0
    paper = Controller(controller_config(load_params(config_path('paper.yaml'))
                                         ['eha_controller']))
    assert paper.filter_eps == () and paper.cfg.filter_gain == 0.0
    cascade = controller_config(params((1, 1, 1), 'eha_controller.design=cascade')
                                ['eha_controller'])
    assert cascade.feedback_filter > 0.0 and Controller(cascade).filter_eps == ()
    eha = Controller(controller_config(params((1, 1, 1))['eha_controller']))
    assert len(eha.filter_eps) == 1 and eha.out.feedback is None


def test_a_non_finite_sample_does_not_stay_in_the_filter() -> None:
    """A diverged (nan) sample gives 0 A; the filter's state restarts from 0 instead of
    carrying the nan into every later plan (observer and estimator off here: they would)."""
    cfg = replace(controller_config(params((1, 1, 1))['eha_controller']), observer=False,
                  flow_adapt=False)
    ctrl = Controller(cfg)
    ref = (0.001, 0.02, 0.3, -1.0)
    ctrl.step(0.0, 0.0, 0.0, 0.0, ref)
    assert ctrl.step(1e-3, math.nan, 0.0, 0.0, ref) == 0.0
    assert ctrl.filter_memory == {2: 0.0}
    u = ctrl.step(2e-3, 1e-5, 0.0, 0.0, ref)
    assert math.isfinite(u) and u != 0.0 and math.isfinite(ctrl.filter_memory[3])
