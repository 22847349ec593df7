"""``eha report BAG [--out DIR] [--json]`` — metrics JSON and the paper's figure from a bag.

Reads any bag of this topic contract (lockstep or realtime sim, or a real actuator: no
``sim/ground_truth``), intact or half-written (a SIGKILL'd recorder's bag is scanned record by
record; ``eha bag repair`` makes it whole), with ``eha_control.bag.run_data`` (the contract's
CDR readers on the raw bytes; its module doc says how the samples are put on one grid), and
writes into ``DIR`` (default ``BAG/report``):

* ``metrics.json`` — the keys of ``eha sim --json`` that a bag can give
  (``eha_control.core.metrics.compute_metrics`` over the complete samples: ``rms_e1_m``,
  ``max_abs_e1_m`` over t >= 0.1 s, ``peak_abs_u_A``, ``saturation_s``, ``mL_settle_s``,
  ``stable`` ...), and what the bag holds:

  - ``bag_complete``: true when every sample the plant published (its final
    ``/diagnostics``: ``samples_expected``) is in the bag on every series topic, false when
    any is missing, null when the bag does not say how many were published and none is
    missing between the first and the newest;
  - ``missing_by_topic``: samples missing per series topic; ``series``: per topic messages,
    expected, present, missing, duplicates, gaps and the largest;
  - ``sources``: the samples by where their current came from (``applied_current``: fresh,
    buffered, uncovered, idle, safe);
  - ``recorder_lag_s``: p50/p90/p99/max of each series message's receive time minus its newest
    sample's stamp (realtime; null in lockstep), ``recorder_lag_by_topic_s``,
    ``recorder_lag_target_s`` (0.05, issue 12) and ``recorder_lag_ok`` (p99 within it);
  - ``recorder``: what the recorder counted itself while running (gaps, DDS-reported losses,
    its lag, its scheduling), from the bag's ``custom_data`` or its last ``/diagnostics``;
  - ``latency_stamp_to_command_s`` (command receive time minus the stamp of the sample it
    answers; realtime), ``latency_state_to_command_s`` (minus the receive time of the
    message it answers; every mode), ``gaps`` (missing samples on any topic, the largest gap,
    duplicates, late commands: later than ``command_delay`` periods, realtime), rates, message
    counts, how the bag was read;
* ``figure.png`` — ``eha_control.analysis.plots.paper_figure``: (a) x1, x1d (b) e1 (c) u, and,
  when the bag has ground truth, (d) mL, mL_hat (e) tau_L, tau_L_hat; missing samples are gaps
  in every line, and their intervals are shaded.

The parameters (the limits used for ``saturation_s`` / ``stable``, ``i_max``, the position
range, ``command_delay``, the sample period) come from ``--params`` if given, else the params
YAML the recorder stored in the bag (``eha.params_yaml``), else the package defaults; the
run's own overrides (``eha run --set``/``--case``/``--seed``/``--delay``), stored beside it
(``eha.overrides``), apply on top (``params_source`` says all of it).  matplotlib is
optional: without it the figure is skipped and the JSON says so.  Exit: 0 stable, 1 unstable
or no usable samples, 2 bad usage or unreadable bag.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from eha_control.bag.run_data import RunData, load_run
from eha_control.core.metrics import TRANSIENT_S, compute_metrics

__all__ = ['build_report', 'jsonable', 'write_report']


def build_report(path: str | Path, *, params_file: str | None = None,
                 ns: str | None = None) -> tuple[dict[str, Any], RunData]:
    """The metrics dict (``metrics.json``) and the joined series of the bag at ``path``."""
    from eha_sim.config import plant_config

    run = load_run(path, params_file=params_file, ns=ns)
    f = run.facts
    params = f.pop('params')
    pc = plant_config(params['eha_sim'])
    i_max = min(float(params['eha_controller']['i_max']), float(params['eha_sim']['i_max']))
    if len(run.t):
        m = compute_metrics(
            t=run.t, x1=run.x1, x1d=run.x1d, u=run.u,
            mL=run.mL, mL_hat=run.mL_hat if run.mL is not None else None,
            i_max=i_max, position_limit=pc.noise.position_range / 2.0,
            diverged=bool(f['diverged']), duration=float(run.t[-1]),
        )
    else:
        m = compute_metrics(t=np.zeros(0), x1=np.zeros(0), x1d=np.zeros(0), u=np.zeros(0),
                            mL=None, mL_hat=None, i_max=i_max, position_limit=1.0,
                            diverged=False, duration=0.0)
        m['stable'] = False
    out: dict[str, Any] = dict(m)
    out.update({
        'case': params['eha_sim']['load_case'],
        'rate_hz': f['nominal_rate_hz'],
        'noise': params['eha_sim']['noise'],
        'observer': params['eha_controller']['observer'],
        'seed': params['eha_sim']['seed'],
        'i_max_A': i_max,
        'x1_source': run.x1_source,
        'transient_s': TRANSIENT_S,
    })
    if f['mode'].startswith('hardware'):
        out['case'] = out['noise'] = out['seed'] = None
    out.update(f)
    return out, run


def _title(path: Path, m: dict[str, Any]) -> str:
    def um(v: float | None) -> str:
        return f'{v * 1e6:.1f} µm' if v is not None else 'n/a'

    u = m.get('peak_abs_u_A')
    parts = [f"RMS e1 {um(m['rms_e1_m'])}", f"max |e1| {um(m['max_abs_e1_m'])} (t >= "
             f'{TRANSIENT_S:g} s)', 'peak |u| ' + (f'{u * 1e3:.1f} mA' if u is not None
                                                    else 'n/a'),
             f"saturated {m['saturation_s']:.3f} s"]
    est = []  # the estimate's figures: a line of their own (the title's width is the plot's)
    if m.get('mL_settle_s') is not None:
        est.append(f"mL settles {m['mL_settle_s']:.3f} s (5 %)")
    if m.get('mL_error_mean_N') is not None:
        est.append(f"mL_hat - mL {m['mL_error_mean_N']:+.1f} ± {m['mL_error_std_N']:.1f} N "
                   'over the last half')
    gaps = m['gaps']
    late = (f", {gaps['late_commands']} late commands" if gaps['late_commands'] is not None
            else '')
    lost = {k: v for k, v in m['missing_by_topic'].items() if v}
    head = (f"{path.name}: {m['mode']}, {m['samples_used']} samples, "
            f"{'stable' if m['stable'] else 'UNSTABLE'}, "
            + (f"MISSING (shaded): {', '.join(f'{k} {v}' for k, v in lost.items())}" if lost
               else 'no sample missing') + late)
    return '\n'.join([head, ', '.join(parts)] + ([', '.join(est)] if est else []))


def jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return jsonable(v.item())
    return v


def write_report(bag: str | Path, out_dir: str | Path | None = None, *,
                 params_file: str | None = None, ns: str | None = None) -> dict[str, Any]:
    """Write ``metrics.json`` and ``figure.png`` for ``bag``; returns the metrics (with paths)."""
    bag = Path(bag)
    out = Path(out_dir) if out_dir else (bag / 'report' if bag.is_dir()
                                         else bag.parent / f'{bag.stem}_report')
    metrics, run = build_report(bag, params_file=params_file, ns=ns)
    out.mkdir(parents=True, exist_ok=True)
    png = out / 'figure.png'
    metrics['plot'] = None
    if len(run.t) < 2:
        metrics['plot_skipped'] = 'fewer than 2 complete samples in the bag'
    else:
        from eha_control.analysis import plots

        g = run.grid  # every sample, NaN where missing: lines break there, gaps shaded
        a = g.arrays if g is not None else {
            'x1': run.x1, 'x1d': run.x1d, 'u': run.u, 'mL': run.mL, 'mL_hat': run.mL_hat,
            'tau': run.tau, 'tau_hat': run.tau_hat}
        try:
            plots.paper_figure(png, g.t if g is not None else run.t, a['x1'], a['x1d'],
                               a['u'], mL=a.get('mL'), mL_hat=a.get('mL_hat'),
                               tau=a.get('tau'), tau_hat=a.get('tau_hat'),
                               title=_title(bag, metrics), i_max=metrics['i_max_A'],
                               gaps=g.missing_intervals if g is not None else ())
            metrics['plot'] = str(png)
        except plots.PlotUnavailable as err:
            metrics['plot_skipped'] = str(err)
    js = out / 'metrics.json'
    metrics['metrics_json'] = str(js)
    js.write_text(json.dumps(jsonable(metrics), indent=2) + '\n')
    return metrics
