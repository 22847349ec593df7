"""``eha compare``: the paper's controller and its baselines side by side — pure Python, no ROS.

Every row runs ``offline.simulate`` on the same plant, the same reference, the same sensor
noise (the same seeds 0 .. --seeds-1) and the same transport delay; only
``eha_controller.controller`` (and its own tuning parameter) changes between rows:

* ``flatness_observer`` — the paper: cascade (or the file's design) + load-torque observer;
* ``flatness`` — the same with the observer off;
* ``dob`` at a low and a high Q-filter bandwidth (``--dob-low``, ``--dob-high``; the high
  default is the Nyquist frequency pi * rate, the widest a sampled filter can be);
* ``pid`` — PID + pressure feedback + velocity/acceleration feed-forward, tuned by
  :func:`pid_tuning` for the rate unless ``--set eha_controller.pid_*`` is given.

Metrics per row (mean and sample std over seeds; ``t >= 0.1 s`` like the paper's RMS):
RMS and max |e1|, peak and RMS commanded current, and two ripple figures

* ``u_ripple_A``: RMS of u minus its centred ``RIPPLE_WINDOW_S`` moving average — the
  high-frequency part of the current (noise amplification shows here);
* ``p_ripple_Pa``: the same for the true load pressure x3 at the samples.

The 10 ms window passes the reference and load harmonics (<= 5 Hz, attenuated < 0.5 %) and
removes the noise and the hydraulic-mode ringing (914 Hz, seen at the sample rate).
A row whose runs are not all stable (``metrics.stable``) is reported as unstable with the
fraction of stable seeds; its numbers average the stable seeds only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from eha_control.core.metrics import TRANSIENT_S
from eha_control.core.model import EHAParams

__all__ = ['METRICS', 'RIPPLE_WINDOW_S', 'Row', 'compare', 'pid_tuning', 'ripple', 'rows']

RIPPLE_WINDOW_S = 0.01  #: centred moving-average window of the ripple figures [s]

#: (key, header, scale to the printed unit, printed unit)
METRICS: tuple[tuple[str, str, float, str], ...] = (
    ('rms_e1_m', 'RMS e1', 1e6, 'um'),
    ('max_abs_e1_m', 'max abs e1', 1e6, 'um'),
    ('peak_abs_u_A', 'peak abs u', 1e3, 'mA'),
    ('rms_u_A', 'RMS u', 1e3, 'mA'),
    ('u_ripple_A', 'u ripple', 1e3, 'mA'),
    ('p_ripple_Pa', 'p ripple', 1e-3, 'kPa'),
)

Row = tuple[str, dict[str, Any]]  #: (label, eha_controller overrides)


def ripple(t: np.ndarray, v: np.ndarray, window_s: float = RIPPLE_WINDOW_S) -> float | None:
    """RMS over t >= TRANSIENT_S of v minus its centred moving average of ``window_s``.

    Only samples whose whole window lies inside the run are used.
    """
    if len(t) < 3 or not np.all(np.isfinite(v)):
        return None
    dt = float(t[1] - t[0])
    k = max(1, int(round(window_s / dt)))
    k += 1 - k % 2  # odd, so the window is centred
    if len(v) < k:
        return None
    c = np.concatenate(([0.0], np.cumsum(v, dtype=float)))
    ma = (c[k:] - c[:-k]) / k  # mean of v[i : i + k], centred at i + k // 2
    centre = v[k // 2: len(v) - k // 2]
    tc = t[k // 2: len(v) - k // 2]
    sel = tc >= TRANSIENT_S
    if not np.any(sel):
        return None
    return float(np.sqrt(np.mean((centre[sel] - ma[sel]) ** 2)))


def pid_tuning(model: EHAParams, rate_hz: float) -> tuple[float, float]:
    """(pid_bandwidth [rad/s], pid_zeta) for a rate — the rule ``eha compare`` applies.

    If the hydraulic mode wh lies well below the Nyquist frequency (wh T < pi / 5, i.e. above
    ~9 kHz for the paper's EHA) the pressure feedback damps it (zeta = 0.7) and the position
    poles sit a decade and a half below it (w = wh / 20).  Otherwise a sampled loop cannot
    damp it: the pair keeps its open-loop damping beta / (2 wh) (as config/eha.yaml's
    ``keep_mode``) and the position poles are w = 2 pi rate / 200.  Both constants came from a
    grid of w and zeta at 1 kHz (delay 1) and 50 kHz; see the README, "Beyond the paper".
    """
    wh = model.hydraulic_frequency
    dt = 1.0 / rate_hz
    if wh * dt < math.pi / 5.0:
        return wh / 20.0, 0.7
    zeta0 = max(model.beta + model.b / model.m, 1e-9) / (2.0 * wh)
    return 2.0 * math.pi * rate_hz / 200.0, zeta0


def rows(params: dict[str, dict[str, Any]], dob_low: float, dob_high: float | None,
         pid_overridden: bool) -> list[Row]:
    """The compared rows (label, overrides of ``eha_controller``) for validated params."""
    ctrl = params['eha_controller']
    rate = float(ctrl['rate_hz'])
    high = dob_high if dob_high is not None else math.pi * rate
    out: list[Row] = [
        ('flatness_observer', {'controller': 'flatness_observer'}),
        ('flatness', {'controller': 'flatness'}),
        (f'dob wq={dob_low:g}', {'controller': 'dob', 'dob_bandwidth': float(dob_low)}),
        (f'dob wq={high:.4g}', {'controller': 'dob', 'dob_bandwidth': float(high)}),
    ]
    pid: dict[str, Any] = {'controller': 'pid'}
    if not pid_overridden:
        from eha_control.params import controller_config

        w, z = pid_tuning(controller_config(ctrl).model, rate)
        pid.update(pid_bandwidth=float(w), pid_zeta=float(z))
    out.append((f"pid w={pid.get('pid_bandwidth', ctrl['pid_bandwidth']):.3g}", pid))
    return out


def _stats(values: list[float | None]) -> dict[str, float | None]:
    ok = [v for v in values if v is not None and math.isfinite(v)]
    if not ok:
        return {'mean': None, 'std': None, 'min': None, 'max': None}
    a = np.asarray(ok)
    return {'mean': float(a.mean()), 'std': float(a.std(ddof=1)) if len(a) > 1 else 0.0,
            'min': float(a.min()), 'max': float(a.max())}


def run_row(params: dict[str, dict[str, Any]], overrides: dict[str, Any], case: int,
            seeds: list[int], duration: float, delay: int) -> dict[str, Any]:
    """All seeds of one (controller, case): per-seed metrics, their spread, seed 0's e1."""
    from eha_control.analysis.offline import simulate

    per_seed: list[dict[str, Any]] = []
    trace = None
    for seed in seeds:
        p = {node: dict(values) for node, values in params.items()}
        p['eha_controller'].update(overrides)
        p['eha_sim']['load_case'] = case
        p['eha_sim']['seed'] = seed
        try:
            res = simulate(p, duration, delay)
        except (ValueError, ArithmeticError, FloatingPointError) as exc:
            per_seed.append({'seed': seed, 'stable': False, 'error': str(exc)})
            continue
        m = dict(res.metrics)
        m['u_ripple_A'] = ripple(res.t, res.u)
        m['p_ripple_Pa'] = ripple(res.t, res.x[:, 2])
        m['seed'] = seed
        per_seed.append(m)
        if trace is None:
            trace = (res.t, res.x[:, 0] - res.ref[:, 0])
    stable = [bool(m.get('stable')) for m in per_seed]
    row: dict[str, Any] = {
        'case': case,
        'stable': all(stable),
        'stable_fraction': sum(stable) / len(stable) if stable else 0.0,
        'seeds': seeds,
    }
    for key, *_ in METRICS:
        s = _stats([m.get(key) if m.get('stable') else None for m in per_seed])
        row[key] = s['mean']
        row[f'{key}_std'] = s['std']
        row[f'{key}_min'] = s['min']
        row[f'{key}_max'] = s['max']
    row['per_seed'] = per_seed
    row['_trace'] = trace
    return row


def compare(params: dict[str, dict[str, Any]], cases: list[int], seeds: list[int],
            duration: float, delay: int, table_rows: list[Row]) -> list[dict[str, Any]]:
    """Run every (row, case) and return the result rows (``_trace`` holds seed 0's e1)."""
    out = []
    for case in cases:
        for label, overrides in table_rows:
            r = run_row(params, overrides, case, seeds, duration, delay)
            r = {'controller': overrides['controller'], 'label': label, **r}
            for key in ('dob_bandwidth', 'pid_bandwidth', 'pid_zeta'):
                if key in overrides:
                    r[key] = overrides[key]
                elif overrides['controller'] in ('dob', 'pid') and key.startswith(
                        overrides['controller']):
                    r[key] = params['eha_controller'][key]
            out.append(r)
    return out


def _fmt(row: dict[str, Any], key: str, scale: float) -> str:
    mean, std = row.get(key), row.get(f'{key}_std')
    if mean is None:
        return 'n/a'
    digits = 3
    return f'{mean * scale:.{digits}g} ± {(std or 0.0) * scale:.2g}'


def markdown(results: list[dict[str, Any]], n_seeds: int) -> str:
    head = ['case', 'controller', 'stable'] + [f'{h} [{u}]' for _, h, _, u in METRICS]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in results:
        st = 'yes' if r['stable'] else f"NO ({r['stable_fraction'] * n_seeds:.0f}/{n_seeds})"
        cells = [str(r['case']), r['label'], st] + [_fmt(r, k, s) for k, _, s, _ in METRICS]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def figures(results: list[dict[str, Any]], out: Path, title: str) -> list[str]:
    """One PNG per case overlaying e1 (seed 0) of every controller; returns the paths."""
    from eha_control.analysis.plots import _pyplot  # lazy: Agg backend, only when drawing

    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for case in sorted({r['case'] for r in results}):
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for r in (r for r in results if r['case'] == case):
            tr = r.get('_trace')
            if tr is None:
                continue
            t, e1 = tr
            style = '-' if r['stable'] else ':'
            ax.plot(t, e1 * 1e6, style, lw=0.8, label=r['label'] + ('' if r['stable']
                                                                     else ' (unstable)'))
        ax.axvspan(0.0, TRANSIENT_S, color='0.9', zorder=0)
        ax.set_xlabel('t [s]')
        ax.set_ylabel('e1 = x1 - x1d [um]')
        ax.set_title(f'{title} — case {case}')
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8, loc='upper right')
        lim = [abs(r.get('max_abs_e1_m') or 0.0) for r in results if r['case'] == case]
        if lim and max(lim) > 0:
            ax.set_ylim(-1.3e6 * max(lim), 1.3e6 * max(lim))
        path = out / f'compare_case{case}.png'
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(str(path))
    return paths
