"""``eha check``: spectral radius of the sampled closed loop (``eha_control.analysis.linear``)."""

from __future__ import annotations

import argparse
import json
import sys

from eha_control.analysis import linear
from eha_control.analysis.linear import robust_radius, sweep_radius
from eha_control.params import ParamError, load_params, parse_override

#: plant factors ``--sweep`` may scan
SWEEPABLE = ('alpha', 'beta', 'gamma', 'm', 'Ps', 'A', 'kv', 'k', 'b')

__all__ = ['main']


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='eha check', description=linear.__doc__.split('\n\n')[0])
    ap.add_argument('params', metavar='FILE', help='params YAML (e.g. config/eha.yaml)')
    ap.add_argument('--rate', type=float, default=None, help='sample rate [Hz] (default: file)')
    ap.add_argument('--delay', type=int, default=None,
                    help="transport delay [samples] (default: the file's command_delay)")
    ap.add_argument('--spread', type=float, default=0.2, help='+- relative plant spread (0.2)')
    ap.add_argument('--points', type=int, default=5, help='grid points per axis (5)')
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    ap.add_argument('--sweep', action='append', default=[], metavar='NAME=LO:HI:STEP',
                    help='instead of the 3-D grid: one-dimensional grids of one plant factor '
                         f'({", ".join(SWEEPABLE)}; the others nominal), e.g. '
                         'alpha=0.7:1.3:0.005; repeatable')
    args = ap.parse_args(argv)
    if args.delay is not None and args.delay < 0:
        ap.error(f'--delay must be >= 0, got {args.delay}')
    if not 0.0 <= args.spread < 1.0:  # also nan: never a traceback
        ap.error(f'--spread must be in [0, 1), got {args.spread}')
    if args.points < 1:
        ap.error(f'--points must be >= 1, got {args.points}')
    grids = []
    for text in args.sweep:
        from eha_control.analysis.robust import parse_sweep

        try:
            grids.append(parse_sweep(text, names=SWEEPABLE))
        except ValueError as exc:
            ap.error(str(exc))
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
    if args.delay is None:
        args.delay = int(params['eha_sim']['command_delay'])
    try:
        if grids:
            return _sweep(args, params, grids)
        res = robust_radius(params, args.delay, args.spread, args.points)
    except ValueError as exc:  # e.g. a loop timing that cannot run (horizon < batch)
        print(f'eha check: {exc}', file=sys.stderr)
        return 2
    res.update({'params': str(args.params), 'rate_hz': params['eha_controller']['rate_hz'],
                'delay': args.delay})
    if args.json:
        print(json.dumps(res))
    else:
        verdict = 'STABLE' if res['stable'] else 'UNSTABLE'
        print(f"{args.params} at {res['rate_hz']:g} Hz, delay {args.delay}{_period(res)}: "
              f"{verdict}")
        print(f"  spectral radius nominal {res['spectral_radius_nominal']:.4f}, worst "
              f"{res['spectral_radius_worst']:.4f} over alpha, gamma, m x "
              f"[{1 - args.spread:g}, {1 + args.spread:g}] (worst at {res['worst_at']})")
        if res['spectral_radius_loop_worst'] != res['spectral_radius_worst']:
            print(f"  without the estimator's rest modes: nominal "
                  f"{res['spectral_radius_loop_nominal']:.4f}, worst "
                  f"{res['spectral_radius_loop_worst']:.4f} (at {res['loop_worst_at']})")
    return 0 if res['stable'] else 1


def _period(res: dict) -> str:
    m = res.get('samples_per_message', 1)
    return f', {m} samples per message (radius of the {m}-sample map)' if m > 1 else ''


def _sweep(args: argparse.Namespace, params: dict, grids: list) -> int:
    """``--sweep``: the radius along one-dimensional grids (issue 14)."""
    res = sweep_radius(params, args.delay, grids)
    res.update({'params': str(args.params), 'rate_hz': params['eha_controller']['rate_hz'],
                'delay': args.delay})
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{args.params} at {res['rate_hz']:g} Hz, delay {args.delay}{_period(res)}: "
              f"{'STABLE' if res['stable'] else 'UNSTABLE'} along the grids")
        for e in res['sweeps']:
            f, w, lw = e['factors'], e['worst'], e['loop_worst']
            print(f"  {e['param']} x [{f[0]:g}, {f[-1]:g}], {e['points']} points: worst "
                  f"radius {w['spectral_radius']:.6f} at x{w['factor']:g}; loop alone "
                  f"{lw['spectral_radius']:.6f} at x{lw['factor']:g}")
    return 0 if res['stable'] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
