"""The paper's figure layout for one run — shared by ``eha sim --plot`` and ``eha report``.

matplotlib is an optional extra: it is imported lazily, with the non-interactive Agg backend,
only when a figure is drawn.  ``matplotlib_available()`` lets callers say "plot skipped"
instead of failing when it is missing.

Panels (top to bottom, shared time axis):

(a) x1 and x1d [mm]      (b) e1 = x1 - x1d [µm or mm]      (c) u [mA]
(d) mL and mL_hat [N]    (e) tau_L and tau_L_hat [N]

(d) and (e) are drawn when their series are given; a panel whose ground truth is missing
(a real actuator has no ``sim/ground_truth``) shows the estimate alone, and a panel with
neither series is left out.  The first ``TRANSIENT_S`` seconds (start-up, excluded from the
RMS) are shaded on every panel.

Missing samples (a bag that lost some, ``eha report``) are NaN in the series, so every line
stops at the last sample before a gap and starts again after it — a gap is never drawn as a
straight line across it — and each interval of ``gaps`` is shaded (hatched red) on every
panel.  ``figure`` builds the figure and returns it (tests read the plotted arrays and the
shaded spans from it); ``paper_figure`` writes it to a file.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from eha_control.core.metrics import TRANSIENT_S

__all__ = ['GAP_LABEL', 'PlotUnavailable', 'figure', 'matplotlib_available', 'paper_figure']


#: the legend entry of the shaded intervals of missing samples
GAP_LABEL = 'missing samples (not in the bag)'


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed (it is the optional ``plot`` extra)."""


def matplotlib_available() -> bool:
    return importlib.util.find_spec('matplotlib') is not None


def _pyplot() -> Any:
    if not matplotlib_available():
        msg = 'matplotlib is not installed (pip install matplotlib); plot skipped'
        raise PlotUnavailable(msg)
    import matplotlib

    matplotlib.use('Agg', force=True)
    import matplotlib.pyplot as plt

    return plt


def _arr(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float)
    return a if a.size else None


def paper_figure(path: str | Path, *args: Any, dpi: int = 120, **kwargs: Any) -> Path:
    """Write ``figure(*args, **kwargs)`` to ``path`` (PNG, or any format matplotlib infers)
    and return it.  Raises ``PlotUnavailable`` when matplotlib is missing."""
    plt = _pyplot()
    fig = figure(*args, **kwargs)
    try:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


def figure(
    t: Any,
    x1: Any,
    x1d: Any,
    u: Any,
    mL: Any = None,
    mL_hat: Any = None,
    tau: Any = None,
    tau_hat: Any = None,
    title: str = '',
    *,
    t_u: Any = None,
    i_max: float | None = None,
    gaps: Any = (),
) -> Any:
    """The run's figure (a matplotlib ``Figure``; the caller closes it).

    ``t`` [s], ``x1``/``x1d`` [m], ``u`` [A], ``mL``/``mL_hat``/``tau``/``tau_hat`` [N], all on
    the time base ``t`` (``u`` may have its own, ``t_u``), NaN where a sample is missing.
    ``e1 = x1 - x1d`` is computed here.  ``i_max`` [A], if given, draws the current limit on
    (c).  ``gaps``: [(t_start, t_end)] [s] of missing samples, shaded on every panel."""
    plt = _pyplot()
    t = np.asarray(t, dtype=float)
    x1 = np.asarray(x1, dtype=float)
    x1d = np.asarray(x1d, dtype=float)
    u = np.asarray(u, dtype=float)
    tu = t if t_u is None else np.asarray(t_u, dtype=float)
    if not (len(t) == len(x1) == len(x1d)):
        msg = f'paper_figure: t, x1, x1d lengths differ ({len(t)}, {len(x1)}, {len(x1d)})'
        raise ValueError(msg)
    if len(tu) != len(u):
        msg = f'paper_figure: u has {len(u)} samples but its time base {len(tu)}'
        raise ValueError(msg)
    series = {'mL': _arr(mL), 'mL_hat': _arr(mL_hat), 'tau': _arr(tau), 'tau_hat': _arr(tau_hat)}
    panels: list[str] = ['x1', 'e1', 'u']
    if series['mL'] is not None or series['mL_hat'] is not None:
        panels.append('mL')
    if series['tau'] is not None or series['tau_hat'] is not None:
        panels.append('tau')
    fig, axes = plt.subplots(len(panels), 1, sharex=True,
                             figsize=(8.0, 1.9 * len(panels) + 0.9), squeeze=False)
    axes = axes[:, 0]
    t_end = max(float(t[-1]) if len(t) else 0.0, float(tu[-1]) if len(tu) else 0.0)
    for i, (name, ax) in enumerate(zip(panels, axes)):
        _shade(ax, t_end, list(gaps), first=i == 0)
        _panel(ax, name, t, tu, x1, x1d, u, series, i_max)
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.legend(loc='upper right', fontsize=7, framealpha=0.85)
        ax.text(0.005, 0.93, f'({"abcde"[i]})', transform=ax.transAxes, fontsize=9,
                fontweight='bold', va='top',
                bbox={'facecolor': 'white', 'edgecolor': 'none', 'alpha': 0.8, 'pad': 1.0})
    axes[-1].set_xlabel('time t [s]')
    if t_end > 0.0:
        axes[-1].set_xlim(0.0, t_end)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def _shade(ax: Any, t_end: float, gaps: list[tuple[float, float]], first: bool) -> None:
    """The start-up and the intervals of missing samples."""
    if t_end > 0.0:
        ax.axvspan(0.0, min(TRANSIENT_S, t_end), color='0.88', zorder=0,
                   label=f'first {TRANSIENT_S:g} s (start-up)' if first else None)
    for j, (a, b) in enumerate(gaps):
        ax.axvspan(a, b, facecolor='tab:red', alpha=0.18, hatch='//', edgecolor='tab:red',
                   lw=0.0, zorder=0.5, label=GAP_LABEL if first and j == 0 else None)


def _panel(ax: Any, name: str, t: np.ndarray, tu: np.ndarray, x1: np.ndarray,
           x1d: np.ndarray, u: np.ndarray, series: dict[str, np.ndarray | None],
           i_max: float | None) -> None:
    if name == 'x1':
        ax.plot(t, x1 * 1e3, color='tab:blue', lw=1.6, label='x1 (position)')
        ax.plot(t, x1d * 1e3, '--', color='tab:red', lw=1.0, label='x1d (reference)')
        ax.set_ylabel('x1 [mm]')
    elif name == 'e1':
        e1 = x1 - x1d
        finite = e1[np.isfinite(e1)]
        small = finite.size > 0 and float(np.max(np.abs(finite))) < 1e-4
        scale, unit = (1e6, 'µm') if small else (1e3, 'mm')
        ax.plot(t, e1 * scale, color='tab:blue', lw=1.0, label='e1 = x1 - x1d')
        ax.axhline(0.0, color='0.5', lw=0.6)
        ax.set_ylabel(f'e1 [{unit}]')
    elif name == 'u':
        ax.plot(tu, u * 1e3, color='tab:green', lw=1.0, label='u (valve current)')
        if i_max is not None:
            ax.axhline(i_max * 1e3, color='0.4', ls=':', lw=0.8, label='±i_max')
            ax.axhline(-i_max * 1e3, color='0.4', ls=':', lw=0.8)
        ax.set_ylabel('u [mA]')
    else:
        truth, est = series[name], series[f'{name}_hat']
        label = 'mL' if name == 'mL' else 'tau_L'
        if truth is not None:
            ax.plot(t[:len(truth)], truth, '--', color='tab:red', lw=1.2,
                    label=f'{label} (true)')
        if est is not None:
            ax.plot(t[:len(est)], est, color='tab:purple' if name == 'mL' else 'tab:orange',
                    lw=1.0, label=f'{label}_hat ' + ('(observer)' if name == 'mL'
                                                     else '(estimate)'))
        ax.set_ylabel(f'{label} [N]')
