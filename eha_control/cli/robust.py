"""``eha robust``: the vectorised Monte-Carlo (``eha_control.analysis.robust``)."""

from __future__ import annotations

import argparse
import json
import sys

from typing import Any

from eha_control.analysis.robust import (DRAWN, draw_factors, parse_sweep, simulate_batch,
                                         summary, sweep)
from eha_control.core.metrics import TRANSIENT_S
from eha_control.params import ParamError

__all__ = ['main']


def _sweep_main(args: argparse.Namespace, params: dict[str, dict[str, Any]], path: str,
                delay: int, seed: int | None) -> int:
    """``--sweep``: the worst point of each one-dimensional grid (issue 14)."""
    try:
        grids = [parse_sweep(text) for text in args.sweep]
        out, res = sweep(params, grids, args.duration, delay, seed)
    except ValueError as exc:
        print(f'eha robust: {exc}', file=sys.stderr)
        return 2
    rate = params['eha_controller']['rate_hz']
    stable = all(e['stable_fraction'] == 1.0 for e in out)
    worst = max((e['worst']['rms_e1_m'] for e in out if 'worst' in e), default=None)
    timing = (params['eha_sim']['samples_per_message'], params['eha_controller']['horizon'])
    doc = {'params': path, 'rate_hz': rate, 'delay': delay, 'case': params['eha_sim']['load_case'],
           'samples_per_message': timing[0], 'horizon': timing[1],
           'duration_s': args.duration, 'sweeps': out, 'worst_rms_e1_m': worst,
           'stable': stable, 'wall_s': res.wall_s, 'cpu_s': res.cpu_s}
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"eha robust --sweep: {path} at {rate:g} Hz, delay {delay}, {timing[0]} samples "
              f"per message, horizon {timing[1]}, case {doc['case']}, {args.duration:g} s, "
              f"noise seed {out[0]['seed']}; one parameter off at a time")
        for e in out:
            f = e['factors']
            line = f"  {e['param']} x [{f[0]:g}, {f[-1]:g}], {e['points']} points: "
            if 'worst' in e:
                w = e['worst']
                line += (f"worst RMS e1 {w['rms_e1_m'] * 1e6:.2f} um at x{w['factor']:g} "
                         f"(median {e['median_rms_e1_m'] * 1e6:.2f} um)")
            line += f", stable {e['stable_fraction'] * 100:.1f} %"
            if e['unstable_factors']:
                line += f" (unstable at {', '.join(f'x{v:g}' for v in e['unstable_factors'][:8])})"
            print(line)
        print(f"  {sum(e['points'] for e in out)} runs in {res.wall_s:.2f} s wall")
    return 0 if stable else 1


def main(argv: list[str] | None = None) -> int:
    from eha_control.cli.sim import add_common, apply_common

    ap = argparse.ArgumentParser(
        prog='eha robust',
        description='N closed loops at once (vectorised NumPy) with the plant parameters '
                    'alpha, beta, gamma, m, Ps, mL drawn uniformly within +-spread of nominal; '
                    'the controller keeps its nominal model. Exit 0 all stable, 1 some run '
                    'unstable, 2 bad parameters.')
    add_common(ap)
    ap._option_string_actions['--seed'].help = (
        "seed of the parameter draws (default 0); run i's noise seed is eha_sim.seed + i; "
        'with --sweep: the noise seed of every point (default eha_sim.seed)')
    ap.add_argument('--n', type=int, default=200, metavar='N', help='runs (default 200)')
    ap.add_argument('--spread', type=float, default=0.2,
                    help='relative half-width of the uniform draws (default 0.2)')
    ap.add_argument('--delay', type=int, default=None, metavar='N',
                    help="transport delay in samples (default: the controller's delay_comp)")
    ap.add_argument('--duration', type=float, default=2.0, metavar='S', help='run length (2 s)')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    ap.add_argument('--sweep', action='append', default=[], metavar='NAME=LO:HI:STEP',
                    help='instead of the draws: a one-dimensional grid of one plant factor '
                         f'({", ".join(DRAWN)}), the others nominal, every point with the same '
                         'noise seed (--seed, default eha_sim.seed); repeatable; prints the '
                         'worst point of each grid')
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error(f'--n must be >= 1, got {args.n}')
    if not 0.0 <= args.spread < 1.0:
        ap.error(f'--spread must be in [0, 1), got {args.spread}')
    if args.duration <= TRANSIENT_S:
        ap.error(f'--duration must be > {TRANSIENT_S} s, got {args.duration}')
    if args.delay is not None and args.delay < 0:
        ap.error(f'--delay must be >= 0 samples, got {args.delay}')
    seed_arg = args.seed
    draw_seed = args.seed if args.seed is not None else 0
    args.seed = None  # --seed seeds the parameter draws; noise seeds are eha_sim.seed + i
    try:
        params, path = apply_common(args)
    except ParamError as exc:
        print(f'eha robust: {exc}', file=sys.stderr)
        return 2
    delay = args.delay if args.delay is not None else params['eha_controller']['delay_comp']
    if args.sweep:  # issue 14: one-dimensional grids instead of the draws
        return _sweep_main(args, params, path, delay, seed_arg)
    factors = draw_factors(args.n, args.spread, draw_seed)
    try:
        res = simulate_batch(params, factors, args.duration, delay)
    except ValueError as exc:
        print(f'eha robust: {exc}', file=sys.stderr)
        return 2
    out = summary(res)
    rate = params['eha_controller']['rate_hz']
    run_seconds = args.n * args.duration
    out.update({
        'params': path, 'rate_hz': rate, 'delay': delay, 'spread': args.spread,
        'draw_seed': draw_seed, 'duration_s': args.duration, 'drawn': list(DRAWN),
        'case': params['eha_sim']['load_case'], 'wall_s': res.wall_s, 'cpu_s': res.cpu_s,
        'realtime_factor': run_seconds / res.wall_s if res.wall_s > 0 else None,
    })
    if args.json:
        print(json.dumps(out))
    else:
        print(f"eha robust: {args.n} runs of {args.duration:g} s, {path} at {rate:g} Hz, "
              f"delay {delay}, case {out['case']}, {', '.join(DRAWN)} within "
              f"+-{args.spread * 100:g} %")
        print(f"  stable: {out['stable_fraction'] * 100:.1f} %")
        if 'rms_e1_m' in out:
            r = out['rms_e1_m']
            print(f"  RMS e1 [um]: median {r['median'] * 1e6:.3f}, p95 {r['p95'] * 1e6:.3f}, "
                  f"worst {r['worst'] * 1e6:.3f} (run {out['worst_run']['index']})")
            print(f"  max |e1| [um]: median {out['max_abs_e1_m']['median'] * 1e6:.3f}, "
                  f"worst {out['max_abs_e1_m']['worst'] * 1e6:.3f}")
        print(f"  {run_seconds:g} run-seconds in {res.wall_s:.2f} s wall, {res.cpu_s:.2f} s CPU "
              f"({out['realtime_factor']:.0f}x real time, aggregate)")
    return 0 if out['stable_fraction'] == 1.0 else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
