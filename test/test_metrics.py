"""``eha_control.core.metrics``: the estimate's error figures on synthetic runs with a known
bias and noise, and why the settle time alone says little when the estimate is noisy."""

from __future__ import annotations

import numpy as np
import pytest

from eha_control.core.metrics import compute_metrics, estimate_error_text


def _metrics(mL_hat, mL, t):
    z = np.zeros_like(t)
    return compute_metrics(t=t, x1=z, x1d=z, u=z, mL=mL, mL_hat=mL_hat, i_max=0.05,
                           position_limit=0.05, diverged=False, duration=float(t[-1]))


def test_estimate_bias_and_noise_over_the_last_half():
    t = np.arange(4001) * 1e-3
    mL = np.full_like(t, 98.0)
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 7.0, t.size)
    start = np.where(t < 2.0, -50.0, 0.0)  # a wrong first half: not counted
    m = _metrics(mL + 3.8 + noise + start, mL, t)
    half = t >= 2.0
    assert m['mL_error_mean_N'] == pytest.approx(3.8 + noise[half].mean(), rel=1e-12)
    assert m['mL_error_mean_N'] == pytest.approx(3.8, abs=0.5)
    assert m['mL_error_std_N'] == pytest.approx(noise[half].std(), rel=1e-12)
    # 7 N of noise against a 5 % band (4.9 N): the raw estimate leaves the band to the end
    assert m['mL_settle_s'] is None or m['mL_settle_s'] > 3.9
    quiet = _metrics(mL + 3.8 + start, mL, t)
    assert quiet['mL_settle_s'] == pytest.approx(2.0)
    assert quiet['mL_error_mean_N'] == pytest.approx(3.8) and quiet['mL_error_std_N'] < 1e-9
    assert estimate_error_text(quiet) == ('mL_hat - mL over the last half: mean +3.800 N, '
                                          'std 0.000 N')


def test_no_estimate_no_error_figures():
    t = np.arange(101) * 1e-3
    m = _metrics(None, None, t)
    assert m['mL_error_mean_N'] is None and m['mL_error_std_N'] is None
    assert estimate_error_text(m) is None
    bad = _metrics(np.full_like(t, np.nan), np.full_like(t, 98.0), t)
    assert bad['mL_error_mean_N'] is None
