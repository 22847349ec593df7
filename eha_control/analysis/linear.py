"""``eha check``: stability of the *sampled* closed loop (ZOH + transport delay), pure NumPy.

The continuous-time proof of the paper (eq. 17) says nothing about a 1 kHz implementation:
the hydraulic mode sqrt(alpha A / m) ~ 914 Hz lies above the 500 Hz Nyquist limit and a
sample of delay sits in the loop.  This module linearises the very code that runs — the
plant's integrator between samples, ``loop.run_loop`` with the controller's ``observe`` and
``plan`` (law, prediction, limits, feedback filter) and the device's ``HorizonBuffer`` — about
the equilibrium x = 0 by central differences, and reports the spectral radius of the map over
one message period.  The loop is locally stable iff the radius is < 1.

With the live loop's timing (``loop.LoopTiming``: M = ``samples_per_message`` samples per
message, deadline d, horizon H) the loop is periodic with period M: the controller observes
every sample but plans once per message.  The map is therefore the M-sample one (the
monodromy matrix of the periodic loop), from just before the first sample of a message to
just before the first sample of the next; with M = 1 it is the one-sample map.

State of the map (at sample 0 of a message whose newest sample is M - 1):

* plant [x1, x2, x3] at sample 0;
* the device's currents for samples 0 .. M + d - 2 (planned by the horizons before; the new
  horizon starts at M - 1 + d);
* the controller's plan memory for samples -1 .. M + delay_comp - 2 (what its prediction and
  the flow estimator read as the commands in flight and the command over each interval;
  the same as the device's when every command arrives, but a state of its own);
* with ``feedback_filter`` (issue 14) the filter's state at the sample before the new
  horizon's first (``Controller.filter_memory``), part of the loop;
* with ``flow_adapt``, the valve-flow gain estimator's memory (``Controller.estimator_state``:
  theta_hat, its nuisance coefficient, the regression filters, the covariance, the previous
  sample and the command over the interval; with ``flow_adapt_regression: position`` psi
  too), linearised at its rest value (theta_hat = 1, filters empty, covariance at its cap).
  At the origin the regression is zero, so the estimator only leaks back to rest there
  (eigenvalues 1 - flow_adapt_leak T per sample); its convergence while moving is shown by
  simulation (``test/test_robust_valve.py``, ``test/test_flow_position.py``).

The observer is frozen at mL_hat = mL (converged): at x1 = 0 its linearisation is neutral
(eq. 20 has rate 0 there), so it is analysed by its own error equation, not here (and its
hold correction, which only moves mL_hat, with it).

Robustness: the same radius for the plant's alpha, gamma and m scaled over a grid of
[1 - spread, 1 + spread] (the controller keeps its nominal model); the worst is reported.
``sweep_radius`` (``eha check --sweep NAME=LO:HI:STEP``, issue 14) scans one plant factor at a
time instead (e.g. alpha and m x [0.7, 1.3] in steps of 0.005).
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import Any

import numpy as np

from eha_control.analysis.loop import LoopTiming, ScalarPlant, run_loop
from eha_control.core.controller import Controller
from eha_control.params import controller_config
from eha_sim.config import plant_config
from eha_sim.horizon import HorizonBuffer
from eha_sim.plant import Plant

__all__ = ['closed_loop_jacobian', 'loop_size', 'robust_radius', 'spectral_radius',
           'sweep_radius']

#: perturbation sizes per state kind (position m, velocity m/s, pressure Pa, current A)
_EPS = {'x1': 1e-7, 'x2': 1e-5, 'x3': 1.0, 'u': 1e-7}


class _Rest:
    """The reference at rest (x1d = 0 and its derivatives), for ``run_loop``."""

    @staticmethod
    def sample(_t: float) -> tuple[float, float, float, float]:
        return (0.0, 0.0, 0.0, 0.0)


def loop_size(params: dict[str, dict[str, Any]], delay: int) -> int:
    """States of the loop itself (plant, the device's currents, the controller's plan memory,
    the feedback filter); the estimator's memory follows them in the map's state."""
    timing = LoopTiming.from_params(params, delay)
    ctrl = Controller(controller_config(params['eha_controller']))
    m, nc = timing.batch, ctrl.cfg.delay_comp
    return 3 + (m + delay - 1) + (m + nc) + len(ctrl.filter_eps)


def closed_loop_jacobian(params: dict[str, dict[str, Any]], delay: int,
                         plant_scale: dict[str, float] | None = None) -> np.ndarray:
    """Jacobian at the origin of the closed-loop map over one message period (M samples; the
    state is the module doc's)."""
    pc = plant_config(params['eha_sim'])
    if plant_scale:
        pc = replace(pc, params=pc.params.scaled(**plant_scale))
    pc = replace(pc, noise=replace(pc.noise, enabled=False))
    if pc.load.case != 1:
        pc = replace(pc, load=replace(pc.load, case=1))
    cc = controller_config(params['eha_controller'])
    cc = replace(cc, observer=False, mL_init=pc.load.mL)
    timing = LoopTiming.from_params(params, delay)
    m, nc = timing.batch, cc.delay_comp
    n_dev, n_mem = m + delay - 1, m + nc
    ctrl = Controller(cc)
    est0 = list(ctrl.estimator_state)
    nf = len(ctrl.filter_eps)
    eps = [_EPS[k] for k in ['x1', 'x2', 'x3'] + ['u'] * (n_dev + n_mem)]
    eps += list(ctrl.filter_eps) + list(ctrl.estimator_eps)
    n = len(eps)
    n0 = 3 + n_dev + n_mem + nf
    plant = Plant(pc)
    side = ScalarPlant(plant)
    areas = (pc.params.A, cc.model.A)
    last: list[float] = []

    def record(_k: int, _y: Any, u: float, _source: int) -> None:
        last[:] = [u]

    def step(xi: np.ndarray) -> np.ndarray:
        v = [float(x) for x in xi]
        plant.x, plant.k = (v[0], v[1], v[2]), 0
        ctrl.reset()
        device = HorizonBuffer(delay, m, zero=0.0)
        device.receive(-1, 0, v[3:3 + n_dev], 0)  # the horizons before, as one
        ctrl.plan_memory = dict(enumerate(v[3 + n_dev:3 + n_dev + n_mem], -1))
        if nf:  # the filter's state at the new horizon's first sample - 1
            ctrl.filter_memory = {m + nc - 2: v[n0 - 1]}
        if est0:
            ctrl.estimator_state = [a + b for a, b in zip(est0, v[n0:])]
        # sgn(u) = +1 at the linearisation point (Remark 2's sign for the horizon's first
        # sample); inside a horizon sgn only enters at second order (u and x3 are ~0)
        ctrl.assume_sign(m + nc - 2, 1.0)
        run_loop(side, ctrl, _Rest(), timing, m, areas, record, device)
        plant.advance(last[0])  # run_loop leaves the last sample's advance to its caller
        cur = [device.current_for(k)[0] for k in range(m, 2 * m + delay - 1)]
        mem = [ctrl.plan_memory[k] for k in range(m - 1, 2 * m + nc - 1)]
        filt = [ctrl.filter_memory[2 * m + nc - 2]] if nf else []
        est = [a - b for a, b in zip(ctrl.estimator_state, est0)]
        return np.array([*plant.x, *cur, *mem, *filt, *est])

    jac = np.empty((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = eps[j]
        jac[:, j] = (step(e) - step(-e)) / (2.0 * eps[j])
    return jac


def spectral_radius(jac: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(jac))))


def robust_radius(params: dict[str, dict[str, Any]], delay: int, spread: float = 0.2,
                  points: int = 5) -> dict[str, Any]:
    """Nominal and worst spectral radius over a grid of plant alpha, gamma, m scalings.

    With ``flow_adapt`` the map also carries the estimator's memory; at rest it is driven by
    the loop but does not act on it (block triangular), so the loop's own radius, that of
    the leading plant/command block, is reported as well (``*_loop``)."""
    n_loop = loop_size(params, delay)

    def radii(scale: dict[str, float] | None) -> tuple[float, float]:
        jac = closed_loop_jacobian(params, delay, scale)
        return spectral_radius(jac), spectral_radius(jac[:n_loop, :n_loop])

    nominal, loop_nominal = radii(None)
    grid = np.linspace(1.0 - spread, 1.0 + spread, points)
    worst, worst_at = nominal, {'alpha': 1.0, 'gamma': 1.0, 'm': 1.0}
    loop_worst, loop_worst_at = loop_nominal, dict(worst_at)
    for a, g, m in itertools.product(grid, grid, grid):
        scale = {'alpha': float(a), 'gamma': float(g), 'm': float(m)}
        r, r_loop = radii(scale)
        if r > worst:
            worst, worst_at = r, scale
        if r_loop > loop_worst:
            loop_worst, loop_worst_at = r_loop, scale
    return {
        'spectral_radius_nominal': nominal,
        'spectral_radius_worst': worst,
        'worst_at': worst_at,
        'spectral_radius_loop_nominal': loop_nominal,
        'spectral_radius_loop_worst': loop_worst,
        'loop_worst_at': loop_worst_at,
        'spread': spread,
        'grid_points_per_axis': points,
        'samples_per_message': LoopTiming.from_params(params, delay).batch,
        'stable': bool(nominal < 1.0 and worst < 1.0),
    }


def sweep_radius(params: dict[str, dict[str, Any]], delay: int,
                 grids: list[tuple[str, np.ndarray]]) -> dict[str, Any]:
    """Issue 14: the radius along one-dimensional grids of plant factors (one parameter off
    at a time, e.g. alpha and m x [0.7, 1.3] in steps of 0.005), estimator memory included;
    the worst point of each grid and overall, and the loop's own radius apart (``*_loop``)."""
    n_loop = loop_size(params, delay)
    out: list[dict[str, Any]] = []
    for name, grid in grids:
        radii, loop = [], []
        for f in grid:
            jac = closed_loop_jacobian(params, delay, {name: float(f)})
            radii.append(spectral_radius(jac))
            loop.append(spectral_radius(jac[:n_loop, :n_loop]))
        i, j = int(np.argmax(radii)), int(np.argmax(loop))
        out.append({'param': name, 'points': len(grid), 'factors': [float(v) for v in grid],
                    'spectral_radius': radii, 'loop_spectral_radius': loop,
                    'worst': {'factor': float(grid[i]), 'spectral_radius': radii[i]},
                    'loop_worst': {'factor': float(grid[j]), 'spectral_radius': loop[j]}})
    worst = max((e['worst']['spectral_radius'] for e in out), default=0.0)
    return {'sweeps': out, 'spectral_radius_worst': worst, 'stable': bool(worst < 1.0),
            'samples_per_message': LoopTiming.from_params(params, delay).batch}
