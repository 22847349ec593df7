"""Run metrics shared by ``eha sim --json``, ``eha run --json`` and ``eha report`` — pure NumPy."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ['Metrics', 'SETTLE_BAND', 'TRANSIENT_S', 'compute_metrics', 'estimate_error_text',
           'settle_time']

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
    e1 = x1 - x1d
    after = t >= TRANSIENT_S
    e_after = e1[after]
    finite = bool(np.all(np.isfinite(e1)) and np.all(np.isfinite(u)))
    rms = float(np.sqrt(np.mean(e_after**2))) if e_after.size and finite else None
    mx = float(np.max(np.abs(e_after))) if e_after.size and finite else None
    at_limit = np.abs(u) >= i_max * (1.0 - 1e-9)
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    late = t >= 0.5 * duration
    saturated_late = bool(np.any(at_limit & late))
    left_range = bool(np.any(np.abs(x1) > position_limit)) if finite else True
    stable = finite and not diverged and not saturated_late and not left_range and (
        len(t) > 0 and t[-1] >= duration - 1.5 * dt)
    out: Metrics = {
        'rms_e1_m': rms,
        'max_abs_e1_m': mx,
        'peak_abs_u_A': float(np.max(np.abs(u))) if finite and u.size else None,
        'rms_u_A': float(np.sqrt(np.mean(u**2))) if finite and u.size else None,
        'saturation_s': float(np.count_nonzero(at_limit) * dt),
        'mL_settle_s': None,
        'mL_error_mean_N': None,
        'mL_error_std_N': None,
        'stable': bool(stable),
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


def estimate_error_text(m: Metrics) -> str | None:
    """The estimate's error figures as ``eha sim`` and ``eha report`` print them."""
    if m.get('mL_error_mean_N') is None:
        return None
    return (f"mL_hat - mL over the last half: mean {m['mL_error_mean_N']:+.3f} N, "
            f"std {m['mL_error_std_N']:.3f} N")
