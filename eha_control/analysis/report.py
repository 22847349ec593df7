"""``eha report BAG [--out DIR] [--json]`` — metrics JSON and the paper's figure from a bag.

Reads any bag of this topic contract (lockstep or realtime sim, or a real actuator: no
``sim/ground_truth``), intact or half-written (a SIGKILL'd recorder's bag is scanned record by
record; ``eha bag repair`` makes it whole), and writes into ``DIR`` (default ``BAG/report``):

* ``metrics.json`` — the keys of ``eha sim --json`` that a bag can give
  (``eha_control.core.metrics.compute_metrics``: ``rms_e1_m``, ``max_abs_e1_m`` over t >= 0.1 s,
  ``peak_abs_u_A``, ``saturation_s``, ``mL_settle_s``, ``stable`` ...), plus message counts
  per topic, gaps (missing samples, samples without a command, late commands), the loop rate
  and latency percentiles from the stamps, and how the bag was read;
* ``figure.png`` — ``eha_control.analysis.plots.paper_figure``: (a) x1, x1d (b) e1 (c) u, and, when
  the bag has ground truth, (d) mL, mL_hat (e) tau_L, tau_L_hat.

Per-sample series are joined on the sample stamp (the contract stamps every message with the
sample it belongs to).  x1 is the noise-free ``sim/ground_truth`` position when the bag has it
(as ``eha sim`` uses the true state), else the measured ``joint_states`` position.  t = 0 is
the first sample (simulated time starts at 0 in lockstep mode).

Latency: ``latency_stamp_to_command_s`` is the receive time of ``valve_command`` in the bag
minus its stamp (= the stamp of the state it answers); it needs stamps and the recorder on
the same clock, so it is null in lockstep (simulated-time stamps).  ``latency_state_to_command_s``
is the receive time of the command minus that of its state, both on the recorder's clock:
valid in every mode.  A command is *late* when that exceeds its deadline, ``command_delay``
sample periods (realtime only: in lockstep the sim waits for every command, so
``late_commands`` is null).

The parameters (the limits used for ``saturation_s`` / ``stable``, ``i_max``, the position
range, ``command_delay``) come from ``--params`` if given, else the params YAML the recorder
stored in the bag (``eha.params_yaml``), else the package defaults; the run's own overrides
(``eha run --set``/``--case``/``--seed``/``--delay``), stored beside it (``eha.overrides``),
apply on top (``params_source`` says all of it).  matplotlib is optional: without it the
figure is skipped and the JSON says so.  Exit: 0 stable, 1 unstable or no usable samples,
2 bad usage or unreadable bag.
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
    head = (f"{path.name}: {m['mode']}, {m['samples_used']} samples, "
            f"{'stable' if m['stable'] else 'UNSTABLE'}, {gaps['missing_samples']} missing "
            f'samples{late}')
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

        try:
            plots.paper_figure(png, run.t, run.x1, run.x1d, run.u, mL=run.mL,
                               mL_hat=run.mL_hat, tau=run.tau, tau_hat=run.tau_hat,
                               title=_title(bag, metrics), i_max=metrics['i_max_A'])
            metrics['plot'] = str(png)
        except plots.PlotUnavailable as err:
            metrics['plot_skipped'] = str(err)
    js = out / 'metrics.json'
    metrics['metrics_json'] = str(js)
    js.write_text(json.dumps(jsonable(metrics), indent=2) + '\n')
    return metrics
