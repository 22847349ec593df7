"""Issue 14's targets for config/eha.yaml at 1 kHz, noise on, 2 s (vectorised, `eha robust`).

* the worst RMS e1 over alpha and m x [0.7, 1.3] in steps of 0.005 <= 15 um, case 1 and 2;
* Monte-Carlo, +-20 % on alpha, beta, gamma, m, Ps, mL: p95 <= 15 um, worst <= 30 um, all
  stable (n = 200 here; `eha robust --n 1000` in docs/control.md);
* nominal case 1 <= 5 um and case 2 <= 6 um, the load estimate's bias within 1 N (case 1).

At the loop timings (M samples per message, deadline d = delay_comp, horizon H) that meet all
of them: M = 1, d = 1 (the schema's) and M = 2, d = 2, H = 8 (the one docs/control.md
recommends).  M = 5, d = 4, H = 16 meets the sweep and the Monte-Carlo (checked here too) but
not the nominal targets (5.18 / 6.63 um; 4.65 / 6.05 um before issue 14).
"""

from __future__ import annotations

import numpy as np
import pytest

from eha_control.analysis.offline import simulate
from eha_control.analysis.robust import draw_factors, parse_sweep, simulate_batch, summary, sweep
from eha_control.params import config_path, load_params, parse_override

pytestmark = pytest.mark.slow

ALL_TARGETS = [(1, 1, 1), (2, 2, 8)]
ROBUST_ONLY = [(5, 4, 16)]


def params(case: int, timing: tuple[int, int, int], *sets: str) -> dict:
    m, d, h = timing
    p = load_params(config_path('eha.yaml'))
    for item in (f'eha_sim.load_case={case}', f'eha_sim.samples_per_message={m}',
                 f'eha_sim.command_delay={d}', f'eha_controller.delay_comp={d}',
                 f'eha_controller.horizon={h}', *sets):
        parse_override(item, p)
    return p


@pytest.mark.parametrize('timing', ALL_TARGETS + ROBUST_ONLY)
@pytest.mark.parametrize('case', [1, 2])
def test_no_band_over_alpha_and_m(case: int, timing: tuple[int, int, int]) -> None:
    grids = [parse_sweep('alpha=0.7:1.3:0.005'), parse_sweep('m=0.7:1.3:0.005')]
    out, _ = sweep(params(case, timing), grids, 2.0, timing[1])
    for e in out:
        assert e['stable_fraction'] == 1.0, e['unstable_factors']
        assert e['worst']['rms_e1_m'] <= 15e-6, (e['param'], e['worst'])


@pytest.mark.parametrize('timing', ALL_TARGETS + ROBUST_ONLY)
@pytest.mark.parametrize('case', [1, 2])
def test_monte_carlo(case: int, timing: tuple[int, int, int]) -> None:
    res = simulate_batch(params(case, timing), draw_factors(200, 0.2, seed=11), 2.0, timing[1])
    s = summary(res)
    assert s['stable_fraction'] == 1.0, s['unstable_runs']
    assert s['rms_e1_m']['p95'] <= 15e-6 and s['rms_e1_m']['worst'] <= 30e-6, s['rms_e1_m']


@pytest.mark.parametrize('timing', ALL_TARGETS)
@pytest.mark.parametrize(('case', 'limit'), [(1, 5e-6), (2, 6e-6)])
def test_nominal(case: int, limit: float, timing: tuple[int, int, int]) -> None:
    m = simulate(params(case, timing), 2.0, timing[1]).metrics
    assert m['stable'] and m['rms_e1_m'] <= limit, m
    if case == 1:
        assert abs(m['mL_error_mean_N']) <= 1.0, m


def test_the_band_without_the_position_regression() -> None:
    """The same sweep with issue 7's velocity regression finds the band (>= 100 um)."""
    out, _ = sweep(params(1, (2, 2, 8), 'eha_controller.flow_adapt_regression=velocity'),
                   [parse_sweep('alpha=1.18:1.22:0.01')], 2.0, 2)
    assert out[0]['worst']['rms_e1_m'] >= 100e-6 and np.isfinite(out[0]['worst']['factor'])
