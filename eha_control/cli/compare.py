"""``eha compare``: the controllers side by side (``eha_control.analysis.compare``)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from eha_control.analysis.compare import RIPPLE_WINDOW_S, compare, figures, markdown, rows
from eha_control.core.metrics import TRANSIENT_S
from eha_control.params import ParamError

__all__ = ['main']


def _cases(text: str) -> list[int]:
    try:
        out = [int(c) for c in text.split(',') if c.strip()]
    except ValueError:
        out = []
    if not out or any(c not in (1, 2) for c in out):
        msg = f'expected a comma-separated list of load cases 1 and/or 2, got {text!r}'
        raise argparse.ArgumentTypeError(msg)
    return out


def build_parser() -> argparse.ArgumentParser:
    """``eha compare``'s options (the common ones of ``eha sim`` first)."""
    from eha_control.cli.sim import add_common

    ap = argparse.ArgumentParser(
        prog='eha compare',
        description='The paper controller and its baselines on the same plant, noise and '
                    'seeds: one table (markdown, or JSON with --json) and one e1 figure per '
                    'case. Exit 0 all rows stable, 1 some row unstable, 2 bad parameters.')
    add_common(ap)
    ap._option_string_actions['--seed'].help = (
        "first noise seed: each row runs seeds seed .. seed+N-1 (default: the file's)")
    ap.add_argument('--cases', type=_cases, default=[1, 2], metavar='1,2',
                    help='load cases to run (default 1,2)')
    ap.add_argument('--delay', type=int, default=None, metavar='N',
                    help="transport delay in samples (default: the controller's delay_comp)")
    ap.add_argument('--seeds', type=int, default=3, metavar='N',
                    help='noise seeds per row: seed .. seed+N-1 (default 3)')
    ap.add_argument('--duration', type=float, default=2.0, metavar='S', help='run length (2 s)')
    ap.add_argument('--dob-low', type=float, default=10.0, metavar='RAD_S',
                    help='low DOB bandwidth (default 10 rad/s, below the load spectrum)')
    ap.add_argument('--dob-high', type=float, default=None, metavar='RAD_S',
                    help='high DOB bandwidth (default pi * rate, the Nyquist frequency)')
    ap.add_argument('--out', metavar='DIR', default='runs/compare',
                    help='directory for the figures (default runs/compare)')
    ap.add_argument('--no-plot', action='store_true', help='skip the figures')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    return ap


def _print(args: argparse.Namespace, out: dict[str, Any], title: str,
           plot_note: str | None) -> None:
    """The result: one JSON object, or the markdown table with its legend."""
    if args.json:
        print(json.dumps(out))
        return
    print(f'{title}; {args.duration:g} s per run; mean ± std over seeds {out["seeds"]}')
    print()
    print(markdown(out['rows'], args.seeds))
    print()
    print(f'RMS/max over t >= {TRANSIENT_S} s; ripple = RMS of the signal minus its '
          f'centred {RIPPLE_WINDOW_S * 1e3:g} ms moving average; {out["wall_s"]:.1f} s wall')
    for p in out['figures']:
        print(f'figure: {p}')
    if plot_note:
        print(plot_note)


def main(argv: list[str] | None = None) -> int:
    """``eha compare``: the rows on the same plant, noise and seeds; table and figures."""
    from eha_control.cli.sim import apply_common

    ap = build_parser()
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f'--seeds must be >= 1, got {args.seeds}')
    if args.duration <= TRANSIENT_S:
        ap.error(f'--duration must be > {TRANSIENT_S} s, got {args.duration}')
    if args.delay is not None and args.delay < 0:
        ap.error(f'--delay must be >= 0 samples, got {args.delay}')
    if args.dob_low <= 0 or (args.dob_high is not None and args.dob_high <= 0):
        ap.error('--dob-low and --dob-high must be > 0 rad/s')
    if args.case is not None:  # the common --case: one case, same as --cases N
        args.cases = [args.case]
    args.case = None
    try:
        params, path = apply_common(args)
        pid_set = any(s.startswith('eha_controller.pid_') for s in args.set)
        table_rows = rows(params, args.dob_low, args.dob_high, pid_set)
        from eha_control.params import check

        for _, ov in table_rows:  # validate the row parameters like any other
            for name, value in ov.items():
                check('eha_controller', name, value, 'eha compare')
    except ParamError as exc:
        print(f'eha compare: {exc}', file=sys.stderr)
        return 2
    delay = args.delay if args.delay is not None else params['eha_controller']['delay_comp']
    seeds = [int(params['eha_sim']['seed']) + i for i in range(args.seeds)]
    t0 = time.perf_counter()
    results = compare(params, args.cases, seeds, args.duration, delay, table_rows)
    wall = time.perf_counter() - t0
    rate = params['eha_controller']['rate_hz']
    title = (f"eha compare: {Path(path).name} at {rate:g} Hz, delay {delay} "
             f"(delay_comp {params['eha_controller']['delay_comp']}), {args.seeds} seeds")
    plots: list[str] = []
    plot_note = None
    if not args.no_plot:
        try:
            plots = figures(results, Path(args.out), title)
        except Exception as exc:  # noqa: BLE001 - a missing matplotlib must not lose the table
            plot_note = f'figures skipped: {exc}'
    for r in results:
        r.pop('_trace', None)
    all_stable = all(r['stable'] for r in results)
    out = {
        'params': path, 'rate_hz': rate, 'delay': delay,
        'delay_comp': params['eha_controller']['delay_comp'],
        'design': params['eha_controller']['design'], 'duration_s': args.duration,
        'seeds': seeds, 'ripple_window_s': RIPPLE_WINDOW_S, 'transient_s': TRANSIENT_S,
        'rows': results, 'figures': plots, 'wall_s': wall, 'all_stable': all_stable,
    }
    _print(args, out, title, plot_note)
    return 0 if all_stable else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
