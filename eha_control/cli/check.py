"""``eha check``: spectral radius of the sampled closed loop (``eha_control.analysis.linear``)."""

from __future__ import annotations

import argparse
import json
import sys

from eha_control.analysis import linear
from eha_control.analysis.linear import robust_radius
from eha_control.params import ParamError, load_params, parse_override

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
    args = ap.parse_args(argv)
    if args.delay is not None and args.delay < 0:
        ap.error(f'--delay must be >= 0, got {args.delay}')
    if not 0.0 <= args.spread < 1.0:  # also nan: never a traceback
        ap.error(f'--spread must be in [0, 1), got {args.spread}')
    if args.points < 1:
        ap.error(f'--points must be >= 1, got {args.points}')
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
        if res['spectral_radius_loop_worst'] != res['spectral_radius_worst']:
            print(f"  without the estimator's rest modes: nominal "
                  f"{res['spectral_radius_loop_nominal']:.4f}, worst "
                  f"{res['spectral_radius_loop_worst']:.4f} (at {res['loop_worst_at']})")
    return 0 if res['stable'] else 1


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
