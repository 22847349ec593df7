"""``eha sim``: the offline closed loop (no ROS) — metrics as JSON, the paper's figure as PNG."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from eha_control.core.metrics import estimate_error_text
from eha_control.params import ParamError, config_path, load_params, parse_override

__all__ = ['apply_common', 'main']


def add_common(ap: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run a closed loop (sim, run, compare, ...)."""
    ap.add_argument('--params', metavar='FILE', default=None,
                    help='params YAML (default: the packaged config/eha.yaml)')
    ap.add_argument('--case', type=int, choices=(1, 2), default=None,
                    help="load case: 1 constant mL, 2 mL (1 + sin 6 pi t) (default: file's)")
    ap.add_argument('--rate', type=float, default=None, metavar='HZ',
                    help="controller and sample rate (default: file's rate_hz)")
    ap.add_argument('--seed', type=int, default=None, help="noise seed (default: file's)")
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override one parameter, e.g. eha_controller.pole_real=30.0')


def apply_common(args: argparse.Namespace) -> tuple[dict[str, dict[str, Any]], str]:
    """Load the params file and apply the common options; raises ParamError."""
    path = args.params if args.params is not None else str(config_path('eha.yaml'))
    params = load_params(path)
    if args.case is not None:
        parse_override(f'eha_sim.load_case={args.case}', params)
    if args.rate is not None:
        for node in ('eha_sim', 'eha_controller', 'eha_reference'):
            parse_override(f'{node}.rate_hz={args.rate}', params)
    if args.seed is not None:
        parse_override(f'eha_sim.seed={args.seed}', params)
    for item in args.set:
        parse_override(item, params)
    return params, path


def _on_off(text: str) -> bool:
    if text not in ('on', 'off'):
        msg = f"expected 'on' or 'off', got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return text == 'on'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog='eha sim',
        description='Offline closed loop: the controller at --rate with zero-order hold and '
                    '--delay samples of transport delay, the plant integrated finely between '
                    'samples. Exit 0 stable, 1 unstable, 2 bad parameters.')
    add_common(ap)
    ap.add_argument('--delay', type=int, default=None, metavar='N',
                    help='transport delay in samples: the command computed from sample k acts '
                         "from sample k+N (default: the controller's delay_comp)")
    ap.add_argument('--duration', type=float, default=2.0, metavar='S', help='run length (2 s)')
    ap.add_argument('--noise', type=_on_off, default=None, metavar='on|off')
    ap.add_argument('--observer', type=_on_off, default=None, metavar='on|off')
    ap.add_argument('--plot', metavar='PNG', default=None, help="write the paper's figure")
    ap.add_argument('--json', action='store_true', help='print one JSON object of metrics')
    args = ap.parse_args(argv)
    if not (0.0 < args.duration < math.inf):  # also nan: never a traceback
        ap.error(f'--duration must be > 0 s and finite, got {args.duration}')
    if args.delay is not None and args.delay < 0:
        ap.error(f'--delay must be >= 0 samples, got {args.delay}')
    try:
        params, path = apply_common(args)
        if args.noise is not None:
            params['eha_sim']['noise'] = args.noise
        if args.observer is not None:
            params['eha_controller']['observer'] = args.observer
    except ParamError as exc:
        print(f'eha sim: {exc}', file=sys.stderr)
        return 2
    from eha_control.analysis.offline import simulate

    delay = args.delay if args.delay is not None else params['eha_controller']['delay_comp']
    t0 = time.perf_counter()
    res = simulate(params, args.duration, delay)
    wall = time.perf_counter() - t0
    metrics = dict(res.metrics)
    metrics.update({
        'params': path,
        'case': params['eha_sim']['load_case'],
        'rate_hz': params['eha_controller']['rate_hz'],
        'delay': delay,
        'noise': params['eha_sim']['noise'],
        'observer': params['eha_controller']['observer'],
        'seed': params['eha_sim']['seed'],
        'wall_s': wall,
        'realtime_factor': args.duration / wall if wall > 0 else None,
    })
    if args.plot:
        from eha_control.analysis import plots

        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        rms = metrics['rms_e1_m']
        title = (f"eha sim: case {metrics['case']}, {metrics['rate_hz']:g} Hz, delay {delay}, "
                 f"noise {'on' if metrics['noise'] else 'off'} — RMS e1 "
                 + (f'{rms * 1e6:.2f} um' if rms is not None else 'n/a'))
        plots.paper_figure(args.plot, res.t, res.x[:, 0], res.ref[:, 0], res.u,
                           mL=res.mL, mL_hat=res.mL_hat, tau=res.tau, tau_hat=res.tau_hat,
                           title=title)
        metrics['plot'] = args.plot
    if args.json:
        print(json.dumps(metrics))
    else:
        rms, mx = metrics['rms_e1_m'], metrics['max_abs_e1_m']
        print(f"case {metrics['case']} at {metrics['rate_hz']:g} Hz, delay {delay}: "
              f"{'stable' if metrics['stable'] else 'UNSTABLE'}")
        if rms is not None:
            print(f'  RMS e1 {rms * 1e6:.3f} um, max |e1| {mx * 1e6:.3f} um (t >= 0.1 s)')
        if metrics['peak_abs_u_A'] is not None:
            print(f"  peak |u| {metrics['peak_abs_u_A'] * 1e3:.3f} mA, mL settles (5 %) at "
                  f"{metrics['mL_settle_s']} s")
        if (est := estimate_error_text(metrics)) is not None:
            print(f'  {est}')
        print(f"  {args.duration:g} s simulated in {wall:.3f} s "
              f"({metrics['realtime_factor']:.0f}x real time)")
        if args.plot:
            print(f'  figure: {args.plot}')
    return 0 if metrics['stable'] else 1


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
