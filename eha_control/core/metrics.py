"""Run metrics shared by ``eha sim --json``, ``eha run --json`` and ``eha report`` — pure NumPy."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ['Metrics', 'SETTLE_BAND', 'TRANSIENT_S', 'column_metrics', 'compute_metrics',
           'estimate_error_text', 'settle_time']

Metrics = dict[str, Any]
TRANSIENT_S = 0.1  #: RMS and max |e1| are taken over t >= 0.1 s (the paper's start-up)
SETTLE_BAND = 0.05  #: mL_settle_s: |mL_hat - mL| <= 5 % of mL for the rest of the run


def settle_time(t: np.ndarray, est: np.ndarray, truth: np.ndarray,
                band: float = SETTLE_BAND) -> float | None:
    """First time after which |est - truth| <= band |truth| holds to the end; None if never."""
    if len(t) == 0:
        return None
    ok = np.abs(est - truth) <= band * np.abs(truth)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    if len(bad) == 0:
        return float(t[0])
    return float(t[bad[-1] + 1])


def compute_metrics(
    *,
    t: np.ndarray,
    x1: np.ndarray,
    x1d: np.ndarray,
    u: np.ndarray,
    mL: np.ndarray | None,
    mL_hat: np.ndarray | None,
    i_max: float,
    position_limit: float,
    diverged: bool,
    duration: float,
) -> Metrics:
    """Tracking, effort and estimation figures of one run.

    ``stable`` is false if the state diverged (non-finite, left the position range) before
    ``duration``, or if the commanded current reached the limit ``i_max`` in the last half
    of the run (a loop that lives on the current limit has lost control).

    ``mL_settle_s`` judges every sample of the raw estimate, so with sensor noise it comes
    late or never (at 1 kHz the noise on mL_hat is several N against a 5 % band of 4.9 N);
    ``mL_error_mean_N`` and ``mL_error_std_N`` (of mL_hat - mL over the last half of the
    run) separate the estimate's bias from its noise.
    """
    cols = column_metrics(t=t, x1=x1[:, None], x1d=x1d, u=u[:, None], i_max=i_max,
                          position_limit=position_limit, alive=np.array([not diverged]),
                          duration=duration)
    finite = bool(cols['finite'][0])

    def value(key: str) -> float | None:
        v = float(cols[key][0])
        return v if finite and np.isfinite(v) else None

    late = t >= 0.5 * duration
    out: Metrics = {
        'rms_e1_m': value('rms_e1_m'),
        'max_abs_e1_m': value('max_abs_e1_m'),
        'peak_abs_u_A': value('peak_abs_u_A'),
        'rms_u_A': value('rms_u_A'),
        'saturation_s': float(cols['saturation_s'][0]),
        'mL_settle_s': None,
        'mL_error_mean_N': None,
        'mL_error_std_N': None,
        'stable': bool(cols['stable'][0]),
        'duration_s': float(t[-1]) if len(t) else 0.0,
        'samples': len(t),
    }
    if mL is not None and mL_hat is not None and finite:
        out['mL_settle_s'] = settle_time(t, mL_hat, mL)
        err = (mL_hat - mL)[late]
        if err.size and np.all(np.isfinite(err)):
            out['mL_error_mean_N'] = float(np.mean(err))
            out['mL_error_std_N'] = float(np.std(err))
    return out


def column_metrics(*, t: np.ndarray, x1: np.ndarray, x1d: np.ndarray, u: np.ndarray,
                   i_max: float, position_limit: float, alive: np.ndarray, duration: float
                   ) -> dict[str, np.ndarray]:
    """``compute_metrics``'s tracking and effort figures for N runs at once: ``x1`` and ``u``
    of shape (n, N), ``x1d`` of shape (n,), ``alive`` (N,) false for the runs that diverged;
    every figure an array of shape (N,) (nan where a run is not finite)."""
    n_runs = x1.shape[1]
    e1 = x1 - x1d[:, None]
    after = t >= TRANSIENT_S
    finite = np.all(np.isfinite(e1), axis=0) & np.all(np.isfinite(u), axis=0)
    e_after = e1[after]
    with np.errstate(all='ignore'):
        if e_after.size:
            rms = np.sqrt(np.mean(e_after**2, axis=0))
            mx = np.max(np.abs(e_after), axis=0)
        else:
            rms, mx = np.full(n_runs, np.nan), np.full(n_runs, np.nan)
        if u.size:
            peak_u = np.max(np.abs(u), axis=0)
            rms_u = np.sqrt(np.mean(u**2, axis=0))
        else:
            peak_u, rms_u = np.full(n_runs, np.nan), np.full(n_runs, np.nan)
        at_limit = np.abs(u) >= i_max * (1.0 - 1e-9)
        left_range = np.any(np.abs(x1) > position_limit, axis=0)
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    late = t >= 0.5 * duration
    saturated_late = np.any(at_limit & late[:, None], axis=0)
    long_enough = len(t) > 0 and t[-1] >= duration - 1.5 * dt
    stable = finite & alive & ~saturated_late & ~left_range & long_enough
    for arr in (rms, mx, peak_u, rms_u):
        arr[~finite] = np.nan
    return {'rms_e1_m': rms, 'max_abs_e1_m': mx, 'peak_abs_u_A': peak_u, 'rms_u_A': rms_u,
            'saturation_s': np.count_nonzero(at_limit, axis=0) * dt, 'stable': stable,
            'finite': finite}


def estimate_error_text(m: Metrics) -> str | None:
    """The estimate's error figures as ``eha sim`` and ``eha report`` print them."""
    if m.get('mL_error_mean_N') is None:
        return None
    return (f"mL_hat - mL over the last half: mean {m['mL_error_mean_N']:+.3f} N, "
            f"std {m['mL_error_std_N']:.3f} N")
