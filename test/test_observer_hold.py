"""Issue 14: the observer's hold-interval correction (``observer_hold_correction``).

Under a zero-order-hold flow the pressure samples read the inertial pressure m x2'/A times
wp T / (2 tan(wp T / 2)) (-10.3 at 914 Hz, 1 kHz) instead of once; eq. (18) takes the
difference for load.  ``hold_correction_gain`` is that offset per unit acceleration, checked
here against the closed form and against the plant's own samples; fed x3 - kappa x1d''(t_k),
the observer's 1 kHz bias (+3.8 N noise off, +4.5 N with noise) is gone at every loop timing.
x1d''(t_k) comes from the callers of ``Controller.observe``: ``loop.run_loop`` (offline and
the batch) and ``ControllerLoop`` (the controller node) give the same number.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from eha_control.analysis import offline
from eha_control.analysis.loop import LoopTiming, ScalarPlant, run_loop
from eha_control.core.controller import Controller, ControllerConfig
from eha_control.core.controller_loop import ControllerLoop
from eha_control.core.model import EHAParams
from eha_control.core.observer import ALIAS_MIN, hold_correction_gain
from eha_control.params import config_path, controller_config, load_params, parse_override
from eha_control.params import reference_from
from eha_sim.config import plant_config
from eha_sim.plant import LoadProfile, Plant, PlantConfig, SensorNoiseConfig

_P = EHAParams()
T = 1e-3
TIMINGS = [(1, 1, 1), (2, 2, 8), (4, 3, 12), (5, 4, 16)]


def closed_form(p: EHAParams, dt: float) -> float:
    wt = p.hydraulic_frequency * dt
    return p.m / p.A * (wt / (2.0 * math.tan(wt / 2.0)) - 1.0)


@pytest.mark.parametrize('factors', [{}, {'alpha': 0.7}, {'alpha': 1.3}, {'m': 1.3}])
def test_gain_is_the_closed_form(factors: dict[str, float]) -> None:
    p = replace(_P.scaled(**factors), beta=0.0)
    assert hold_correction_gain(p, T) == pytest.approx(closed_form(p, T), rel=1e-6)


def test_nominal_gain_and_its_limits() -> None:
    kappa = hold_correction_gain(_P, T)
    assert kappa == pytest.approx(-11.3 * _P.m / _P.A, rel=0.01)  # -1.12e4 Pa s^2/m
    # the bias it explains: kappa A x2' with x2' = -w^2 x1, as a load mL sin(d x1) ~ mL d x1
    w = 2.0 * math.pi
    assert -kappa * _P.A * w * w / _P.d == pytest.approx(3.6, abs=0.1)
    # at 50 kHz the samples are the pressure (kappa ~ 0), and no gain for a model whose mode
    # aliases to within 1 % of the rate of 0 (alpha x1.2: 1001 Hz at 1 kHz)
    assert abs(hold_correction_gain(_P, 2e-5) * _P.A / _P.m) < 0.01
    assert hold_correction_gain(_P.scaled(alpha=1.2), T) == 0.0
    cycles = _P.scaled(alpha=1.19).hydraulic_frequency * T / (2 * math.pi)
    assert abs(cycles - 1.0) < ALIAS_MIN and hold_correction_gain(_P.scaled(alpha=1.19), T) == 0


def test_gain_matches_the_plant_samples() -> None:
    """The plant (fine ETDRK2, the orifice and beta included) under a ZOH current whose flow
    ramps: the mean of the pressure samples less the continuous pressure is kappa x2'."""
    plant = Plant(PlantConfig(params=_P, load=LoadProfile(0.0, 1),
                              noise=SensorNoiseConfig(enabled=False)))
    n, ramp = 1200, 2.0e-3  # A/s: the flow ramps, x2' ~ const
    x = [plant.x]
    u = np.array([ramp * (k + 0.5) * T for k in range(n)])  # centred on each hold interval
    for k in range(n - 1):
        plant.advance(float(u[k]))
        x.append(plant.x)
    x = np.array(x)
    k0 = 400  # past the start; average over the ringing (86 Hz alias)
    x2, x3 = x[k0:, 1], x[k0:, 2]
    acc = np.polyfit(np.arange(len(x2)) * T, x2, 1)[0]
    cont = _P.m * acc / _P.A  # continuous pressure of that acceleration (k = b = 0, no load)
    offset = float(np.mean(x3)) - cont
    assert offset == pytest.approx(hold_correction_gain(_P, T) * acc, rel=0.05)


def params(*sets: str, case: int = 1, noise: bool = True,
           timing: tuple[int, int, int] = (1, 1, 1)) -> dict[str, dict[str, Any]]:
    m, d, h = timing
    p = load_params(config_path('eha.yaml'))
    for item in (f'eha_sim.load_case={case}', f'eha_sim.noise={str(noise).lower()}',
                 f'eha_sim.samples_per_message={m}', f'eha_sim.command_delay={d}',
                 f'eha_controller.delay_comp={d}', f'eha_controller.horizon={h}', *sets):
        parse_override(item, p)
    return p


@pytest.mark.parametrize('timing', TIMINGS)
def test_no_load_bias_at_1khz(timing: tuple[int, int, int]) -> None:
    """mL_hat - mL over the last half of case 1 at 1 kHz: within 1 N with noise (make demo's
    line read +4.49 N), within 0.1 N without; the same runs without the correction keep the
    bias (> 3 N)."""
    d = timing[1]
    on = offline.simulate(params(timing=timing), 2.0, d).metrics
    assert abs(on['mL_error_mean_N']) <= 1.0, on
    quiet = offline.simulate(params(noise=False, timing=timing), 2.0, d).metrics
    assert abs(quiet['mL_error_mean_N']) <= 0.1, quiet
    off = offline.simulate(params('eha_controller.observer_hold_correction=false',
                                  timing=timing), 2.0, d).metrics
    assert off['mL_error_mean_N'] >= 3.0, off


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_bias_within_1n_for_other_noise_seeds(seed: int) -> None:
    m = offline.simulate(params(f'eha_sim.seed={seed}', timing=(2, 2, 8)), 2.0, 2).metrics
    assert abs(m['mL_error_mean_N']) <= 1.0, m


def test_on_by_default_off_in_a_bare_config_and_the_paper() -> None:
    assert ControllerConfig().observer_hold_correction is False
    paper = controller_config(load_params(config_path('paper.yaml'))['eha_controller'])
    assert paper.observer_hold_correction is False and Controller(paper).hold_kappa == 0.0
    eha = controller_config(load_params(config_path('eha.yaml'))['eha_controller'])
    assert eha.observer_hold_correction
    assert Controller(eha).hold_kappa == pytest.approx(hold_correction_gain(eha.model, T))
    # no observer, nothing to correct
    assert Controller(replace(eha, observer=False)).hold_kappa == 0.0


def _spy(ctrl: Controller) -> list[float]:
    seen: list[float] = []
    update = ctrl.observer.update

    def spy(y1: float, y2: float, y3: float) -> float:
        seen.append(y3)
        return update(y1, y2, y3)

    ctrl.observer.update = spy  # type: ignore[method-assign]
    return seen


def test_observer_sees_the_corrected_pressure() -> None:
    """observe hands the observer x3 - kappa x1d''(t_k) with the acceleration its caller gives
    (at the sample's own time); without one, the sample as measured."""
    ctrl = Controller(controller_config(params(timing=(1, 3, 1))['eha_controller']))
    seen = _spy(ctrl)
    ctrl.observe(0.001, 0.02, 2.0e5, accel=0.5)
    ctrl.observe(0.001, 0.02, 2.0e5)
    assert seen[0] == pytest.approx(2.0e5 - ctrl.hold_kappa * 0.5, rel=1e-12)
    assert ctrl.hold_kappa < 0.0 and seen[0] > 2.0e5
    assert seen[1] == 2.0e5


def test_run_loop_gives_the_reference_acceleration_at_each_sample() -> None:
    """Offline (and the batch): the acceleration handed to observe at sample k is
    x1d''(k T) of the reference itself, whatever the horizon's lead."""
    p = params('eha_controller.lead_s=0.0005', timing=(5, 4, 16))
    cc = controller_config(p['eha_controller'])
    ctrl = Controller(cc)
    got: list[tuple[int, float | None]] = []
    observe = ctrl.observe

    def spy(y1: float, y2: float, y3: float, k: int | None = None,
            accel: float | None = None) -> None:
        observe(y1, y2, y3, k, accel)
        got.append((ctrl.k, accel))

    ctrl.observe = spy  # type: ignore[method-assign]
    reference = reference_from(p['eha_reference'])
    pc = plant_config(p['eha_sim'])
    run_loop(ScalarPlant(Plant(pc)), ctrl, reference, LoopTiming.from_params(p), 40,
             (pc.params.A, cc.model.A), lambda *_: None)
    assert [k for k, _ in got] == list(range(40))
    for k, acc in got:
        assert acc == reference.sample(k * ctrl.dt)[2]
    assert got[0][1] != 0.0  # the sine starts with a jump in x1d''


def test_controller_node_loop_gives_the_same_acceleration() -> None:
    """``ControllerLoop`` (the node's logic, lockstep) takes x1d''(t_k) from its reference
    buffer at the sample's stamp: the very number ``run_loop`` gives, so lockstep stays
    equal to offline."""
    p = params(timing=(5, 4, 16))
    cc = controller_config(p['eha_controller'])
    ctrl = Controller(cc)
    got: list[tuple[int, float | None]] = []
    observe = ctrl.observe

    def spy(y1: float, y2: float, y3: float, k: int | None = None,
            accel: float | None = None) -> None:
        observe(y1, y2, y3, k, accel)
        got.append((ctrl.k, accel))

    ctrl.observe = spy  # type: ignore[method-assign]
    dt_ns = 1_000_000
    loop = ControllerLoop(ctrl, dt_ns=dt_ns, horizon=16, lockstep=True, area=cc.model.A)
    reference = reference_from(p['eha_reference'])
    loop.reference([(j * dt_ns, reference.sample(j * cc.dt)) for j in range(80)])
    for first in range(0, 40, 5):
        loop.message([((first + i) * dt_ns, 0.0, 0.0, 0.0) for i in range(5)])
    assert [k for k, _ in got] == list(range(40))
    for k, acc in got:
        assert acc == reference.sample(k * cc.dt)[2]


def test_correction_is_bit_identical_between_the_batch_and_the_scalar_loop() -> None:
    """The batch (``Controller(cfg, VECTOR, n)``) corrects the same way: mL_hat of a batch
    column equals offline.simulate's (test_robust compares x1 and u as well)."""
    from eha_control.analysis.robust import simulate_batch

    p = params(timing=(5, 4, 16))
    res = simulate_batch(p, {'alpha': np.ones(2)}, 0.5, 4, seeds=np.array([0, 0]), record=True)
    ref = offline.simulate(p, 0.5, 4)
    np.testing.assert_allclose(res.x[:, 0, 0], ref.x[:, 0], rtol=0, atol=1e-12)
