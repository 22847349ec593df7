"""``eha report BAG``: metrics JSON and the figure of a recorded run (``eha_control.analysis.report``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eha_control.analysis.report import jsonable, write_report
from eha_control.core.metrics import TRANSIENT_S, estimate_error_text

__all__ = ['main']


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog='eha report', description='Metrics JSON and the paper figure from a bag of this '
        'contract (lockstep, realtime or hardware; intact or half-written).')
    ap.add_argument('bag', help='bag folder (metadata.yaml + .mcap) or .mcap file')
    ap.add_argument('--out', metavar='DIR', default=None, help='output folder (BAG/report)')
    ap.add_argument('--json', action='store_true', help='print the metrics as one JSON object')
    ap.add_argument('--params', metavar='YAML', default=None,
                    help="the run's params file, if the bag does not store it")
    ap.add_argument('--ns', default=None, help='namespace of the run, if the bag holds several')
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from eha_control.bag import BagError
    from eha_control.params import ParamError

    if not Path(args.bag).exists():
        print(f'eha report: {args.bag}: no such bag', file=sys.stderr)
        return 2
    try:
        m = write_report(args.bag, args.out, params_file=args.params, ns=args.ns)
    except (BagError, ParamError, ValueError, OSError) as err:
        print(f'eha report: {err}', file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(jsonable(m)))
    else:
        rms, mx, u = m['rms_e1_m'], m['max_abs_e1_m'], m['peak_abs_u_A']
        g = m['gaps']
        print(f"{m['bag']}: {m['mode']}, {m['samples_used']} samples over "
              f"{m['duration_s']:.3f} s: {'stable' if m['stable'] else 'UNSTABLE'}")
        if not m['bag_intact']:
            print(f"  warning: {m['bag_warning']} (read by scanning; `eha bag repair` fixes it)")
        if rms is not None:
            print(f'  RMS e1 {rms * 1e6:.3f} um, max |e1| {mx * 1e6:.3f} um (t >= '
                  f'{TRANSIENT_S:g} s), peak |u| {u * 1e3:.3f} mA, saturated '
                  f"{m['saturation_s']:.3f} s, mL settles at "
                  + (f"{m['mL_settle_s']:.3f} s" if m['mL_settle_s'] is not None else 'never'))
        if (est := estimate_error_text(m)) is not None:
            print(f'  {est}')
        lr = m['loop_rate_hz']
        print(f"  loop {lr:.1f} Hz" if lr else '  loop rate n/a', end='')
        lat = m['latency_state_to_command_s']
        if lat:
            print(f", state->command p50 {lat['p50'] * 1e3:.3f} ms p99 "
                  f"{lat['p99'] * 1e3:.3f} ms", end='')
        late = (f"{g['late_commands']} late commands" if g['late_commands'] is not None
                else 'lateness n/a in lockstep')
        print(f'; {late}')
        _print_loss(m)
        for topic, n in m['message_counts'].items():
            print(f'  {topic:<32} {n}')
        print(f"  metrics: {m['metrics_json']}")
        print(f"  figure:  {m['plot']}" if m['plot'] else f"  figure skipped: {m['plot_skipped']}")
    if m['samples_used'] == 0:
        return 1
    return 0 if m['stable'] else 1


def _print_loss(m: dict) -> None:
    """The bag's completeness, the sources of the currents and the recorder's lag."""
    done = {True: 'complete', False: 'INCOMPLETE', None: 'completeness unknown'}
    lost = {k: v for k, v in m['missing_by_topic'].items() if v}
    print(f"  bag {done[m['bag_complete']]}: {m['samples_on_grid']} samples ("
          f"{m['samples_expected_source']})"
          + (': missing ' + ', '.join(f'{k} {v}' for k, v in lost.items()) if lost else ''))
    if m['sources'] is not None:
        print('  currents: ' + ', '.join(f'{v} {k}' for k, v in m['sources'].items()))
    lag = m['recorder_lag_s']
    if lag is not None:
        ok = 'within' if m['recorder_lag_ok'] else 'OVER'
        print(f"  recorder lag p50/p99/max {lag['p50'] * 1e3:.1f}/{lag['p99'] * 1e3:.1f}/"
              f"{lag['max'] * 1e3:.1f} ms ({ok} the {m['recorder_lag_target_s'] * 1e3:g} ms "
              'target for p99)')


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
