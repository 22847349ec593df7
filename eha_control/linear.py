"""``eha check``: stability of the *sampled* closed loop (ZOH + transport delay), pure NumPy.

The continuous-time proof of the paper (eq. 17) says nothing about a 1 kHz implementation:
the hydraulic mode sqrt(alpha A / m) ~ 914 Hz lies above the 500 Hz Nyquist limit and a
sample of delay sits in the loop.  This module linearises the very code that runs — the
plant's integrator between samples, the controller's ``step`` (law, prediction, limits) and
the delay line — about the equilibrium x = 0 by central differences, and reports the
spectral radius of the one-sample map.  The loop is locally stable iff the radius is < 1.

State of the map: plant [x1, x2, x3], the commands in flight (``delay`` samples), and the
controller's copy of the commands it predicts over (``delay_comp`` samples).  The observer
is frozen at mL_hat = mL (converged): at x1 = 0 its linearisation is neutral (eq. 20 has
rate 0 there), so it is analysed by its own error equation, not here.

Robustness: the same radius for the plant's alpha, gamma and m scaled over a grid of
[1 - spread, 1 + spread] (the controller keeps its nominal model); the worst is reported.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import replace
from typing import Any

import numpy as np

from eha_control.controller import Controller
from eha_control.params import ParamError, controller_config, load_params, parse_override
from eha_control.params import plant_config
from eha_sim.plant import Plant

__all__ = ['closed_loop_jacobian', 'main', 'robust_radius', 'spectral_radius']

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
    kinds = ['x1', 'x2', 'x3'] + ['u'] * (delay + nc)
    n = len(kinds)
    ref = (0.0, 0.0, 0.0, 0.0)

    def step(xi: np.ndarray) -> np.ndarray:
        plant = Plant(pc)
        ctrl = Controller(cc)
        plant.x = (float(xi[0]), float(xi[1]), float(xi[2]))
        flight = [float(v) for v in xi[3:3 + delay]]
        ctrl.pending.clear()
        ctrl.pending.extend(float(v) for v in xi[3 + delay:])
        ctrl.u_prev = 1e-12  # fix sgn(u) = +1 at the linearisation point
        u = ctrl.step(0.0, plant.x[0], plant.x[1], plant.x[2], ref)
        flight.append(u)
        plant.advance(flight.pop(0))
        return np.array([*plant.x, *flight, *ctrl.pending])

    jac = np.empty((n, n))
    for j, kind in enumerate(kinds):
        e = np.zeros(n)
        e[j] = _EPS[kind]
        jac[:, j] = (step(e) - step(-e)) / (2.0 * _EPS[kind])
    return jac


def spectral_radius(jac: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(jac))))


def robust_radius(params: dict[str, dict[str, Any]], delay: int, spread: float = 0.2,
                  points: int = 5) -> dict[str, Any]:
    """Nominal and worst spectral radius over a grid of plant alpha, gamma, m scalings."""
    nominal = spectral_radius(closed_loop_jacobian(params, delay))
    grid = np.linspace(1.0 - spread, 1.0 + spread, points)
    worst, worst_at = nominal, {'alpha': 1.0, 'gamma': 1.0, 'm': 1.0}
    for a, g, m in itertools.product(grid, grid, grid):
        scale = {'alpha': float(a), 'gamma': float(g), 'm': float(m)}
        r = spectral_radius(closed_loop_jacobian(params, delay, scale))
        if r > worst:
            worst, worst_at = r, scale
    return {
        'spectral_radius_nominal': nominal,
        'spectral_radius_worst': worst,
        'worst_at': worst_at,
        'spread': spread,
        'grid_points_per_axis': points,
        'stable': bool(nominal < 1.0 and worst < 1.0),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='eha check', description=__doc__.split('\n\n')[0])
    ap.add_argument('params', metavar='FILE', help='params YAML (e.g. config/eha.yaml)')
    ap.add_argument('--rate', type=float, default=None, help='sample rate [Hz] (default: file)')
    ap.add_argument('--delay', type=int, default=1, help='transport delay [samples] (1)')
    ap.add_argument('--spread', type=float, default=0.2, help='+- relative plant spread (0.2)')
    ap.add_argument('--points', type=int, default=5, help='grid points per axis (5)')
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    args = ap.parse_args(argv)
    if args.delay < 0:
        ap.error(f'--delay must be >= 0, got {args.delay}')
    try:
        params = load_params(args.params)
        if args.rate is not None:
            parse_override(f'eha_sim.rate_hz={args.rate}', params)
            parse_override(f'eha_controller.rate_hz={args.rate}', params)
        for item in args.set:
            parse_override(item, params)
    except ParamError as exc:
        print(f'eha check: {exc}', file=sys.stderr)
        return 2
    res = robust_radius(params, args.delay, args.spread, args.points)
    res.update({'params': str(args.params), 'rate_hz': params['eha_controller']['rate_hz'],
                'delay': args.delay})
    if args.json:
        print(json.dumps(res))
    else:
        verdict = 'STABLE' if res['stable'] else 'UNSTABLE'
        print(f"{args.params} at {res['rate_hz']:g} Hz, delay {args.delay}: {verdict}")
        print(f"  spectral radius nominal {res['spectral_radius_nominal']:.4f}, worst "
              f"{res['spectral_radius_worst']:.4f} over alpha, gamma, m x "
              f"[{1 - args.spread:g}, {1 + args.spread:g}] (worst at {res['worst_at']})")
    return 0 if res['stable'] else 1


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
