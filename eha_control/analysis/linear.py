"""``eha check``: stability of the *sampled* closed loop (ZOH + transport delay), pure NumPy.

The continuous-time proof of the paper (eq. 17) says nothing about a 1 kHz implementation:
the hydraulic mode sqrt(alpha A / m) ~ 914 Hz lies above the 500 Hz Nyquist limit and a
sample of delay sits in the loop.  This module linearises the very code that runs — the
plant's integrator between samples, the controller's ``step`` (law, prediction, limits) and
the delay line — about the equilibrium x = 0 by central differences, and reports the
spectral radius of the one-sample map.  The loop is locally stable iff the radius is < 1.

State of the map: plant [x1, x2, x3], the commands in flight (``delay`` samples), the
controller's copy of the commands it predicts over (``delay_comp`` samples) and, with
``flow_adapt``, the valve-flow gain estimator's memory (``Controller.estimator_state``: theta_hat,
its nuisance coefficient, the regression filters, the covariance, the previous sample and
the command over the interval), linearised at its rest value (theta_hat = 1, filters empty,
covariance at its cap).  At the origin the regression is zero, so the estimator only
leaks back to rest there (eigenvalues 1 - flow_adapt_leak T); its convergence while moving
is shown by simulation (``test/test_robust_valve.py``).  The observer
is frozen at mL_hat = mL (converged): at x1 = 0 its linearisation is neutral (eq. 20 has
rate 0 there), so it is analysed by its own error equation, not here.

Robustness: the same radius for the plant's alpha, gamma and m scaled over a grid of
[1 - spread, 1 + spread] (the controller keeps its nominal model); the worst is reported.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import Any

import numpy as np

from eha_control.core.controller import Controller
from eha_control.params import controller_config
from eha_sim.config import plant_config
from eha_sim.plant import Plant

__all__ = ['closed_loop_jacobian', 'robust_radius', 'spectral_radius']

#: perturbation sizes per state kind (position m, velocity m/s, pressure Pa, current A)
_EPS = {'x1': 1e-7, 'x2': 1e-5, 'x3': 1.0, 'u': 1e-7}


def closed_loop_jacobian(params: dict[str, dict[str, Any]], delay: int,
                         plant_scale: dict[str, float] | None = None) -> np.ndarray:
    """Jacobian of the one-sample closed-loop map at the origin."""
    pc = plant_config(params['eha_sim'])
    if plant_scale:
        pc = replace(pc, params=pc.params.scaled(**plant_scale))
    pc = replace(pc, noise=replace(pc.noise, enabled=False))
    cc = controller_config(params['eha_controller'])
    cc = replace(cc, observer=False, mL_init=pc.load.mL)
    if pc.load.case != 1:
        pc = replace(pc, load=replace(pc.load, case=1))
    nc = cc.delay_comp
    rest = Controller(cc)
    est0 = list(rest.estimator_state)
    eps = [_EPS[k] for k in ['x1', 'x2', 'x3'] + ['u'] * (delay + nc)]
    eps += list(rest.estimator_eps)
    n = len(eps)
    n0 = 3 + delay + nc
    ref = (0.0, 0.0, 0.0, 0.0)

    def step(xi: np.ndarray) -> np.ndarray:
        plant = Plant(pc)
        ctrl = Controller(cc)
        plant.x = (float(xi[0]), float(xi[1]), float(xi[2]))
        flight = [float(v) for v in xi[3:3 + delay]]
        ctrl.pending = [float(v) for v in xi[3 + delay:n0]]
        if est0:
            ctrl.estimator_state = [a + float(b) for a, b in zip(est0, xi[n0:])]
        # sgn(u) = +1 at the linearisation point: a fresh controller starts with it
        u = ctrl.step(0.0, plant.x[0], plant.x[1], plant.x[2], ref)
        flight.append(u)
        plant.advance(flight.pop(0))
        est = [a - b for a, b in zip(ctrl.estimator_state, est0)]
        return np.array([*plant.x, *flight, *ctrl.pending, *est])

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
    n_loop = 3 + delay + int(params['eha_controller']['delay_comp'])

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
        'stable': bool(nominal < 1.0 and worst < 1.0),
    }
