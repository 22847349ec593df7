"""The issue's targets, measured by `eha sim --json` (2 s runs) and `eha check`."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PAPER = ['--params', 'config/paper.yaml', '--rate', '50000', '--delay', '0']


def sim(*args: str) -> dict:
    proc = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'sim', '--json', *args],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode in (0, 1), proc.stderr
    res = json.loads(proc.stdout)
    assert proc.returncode == (0 if res['stable'] else 1), (proc.returncode, res)
    return res


def check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'check', *args, '--json'],
                          capture_output=True, text=True, timeout=120, check=False)


@pytest.mark.slow
def test_paper_mode_case1_and_observer_worth() -> None:
    on = sim(*PAPER, '--case', '1', '--noise', 'on')
    assert on['stable'] and on['rms_e1_m'] <= 2.5e-6, on
    quiet = sim(*PAPER, '--case', '1', '--noise', 'off')
    assert quiet['mL_settle_s'] is not None and quiet['mL_settle_s'] <= 0.12, quiet
    off = sim(*PAPER, '--case', '1', '--noise', 'on', '--observer', 'off')
    assert off['rms_e1_m'] >= 50 * on['rms_e1_m'], (off, on)


@pytest.mark.slow
def test_paper_mode_case2() -> None:
    res = sim(*PAPER, '--case', '2', '--noise', 'on')
    assert res['stable'] and res['rms_e1_m'] <= 20e-6, res


#: issue 14's nominal targets (5 and 6 um) are missed at the live loop's timing: a known,
#: reported gap (docs/control.md, "Resonance band"); strict, so meeting them fails this mark
NOMINAL_MISS = pytest.mark.xfail(
    strict=True, reason='issue 14: 5.18 / 6.63 um at the 5/4/16 timing against 5 / 6 um '
    '(4.65 / 6.05 with its terms off): docs/control.md, Resonance band')


@NOMINAL_MISS
@pytest.mark.parametrize('case,limit', [(1, 5e-6), (2, 6e-6)])
def test_1khz_design_nominal(case: int, limit: float) -> None:
    # the file's own timing (5 samples per message, deadline = delay_comp = 4, horizon 16)
    res = sim('--params', 'config/eha.yaml', '--rate', '1000', '--noise', 'on', '--case', str(case))
    assert res['stable'] and res['rms_e1_m'] <= limit, res


#: RMS e1 [um] of `eha sim --rate 1000` (config/eha.yaml at its own timing 5/4/16, seed 0)
#: with one plant parameter off by -20 % / +20 %, load cases 1 and 2, measured 2026-12-17
#: with the issue 14 design (nominal: 5.18 and 6.63 um).  The runs are seeded, so these are exact figures of today's code, not samples.
PLANT_OFF_RMS_UM = {
    ('alpha', 0.8): (5.28, 6.91), ('alpha', 1.2): (8.16, 9.05),
    ('gamma', 0.8): (8.41, 9.39), ('gamma', 1.2): (4.85, 6.37),
    ('m', 0.8): (5.79, 7.00), ('m', 1.2): (5.18, 6.61),
}


@pytest.mark.slow
@pytest.mark.parametrize('name', ['alpha', 'gamma', 'm'])
@pytest.mark.parametrize('factor', [0.8, 1.2])
def test_1khz_design_stable_with_plant_off_by_20_percent(name: str, factor: float) -> None:
    """Stable, and tracking: RMS e1 within 1.5 times today's figure for that mismatch and
    never on the current limit.  (Before, only ``stable`` was asserted, which a loop that
    merely stays inside the stroke passes: a 10 mm sine the loop did not follow at all would
    be ~7 mm RMS.)  The margin of 1.5 leaves room for a deliberate design change; a change
    that costs half again the tracking error under a 20 % plant error has to update the
    table, and say so."""
    from eha_control.core.model import EHAParams

    value = getattr(EHAParams(), name) * factor
    for case, today_um in zip((1, 2), PLANT_OFF_RMS_UM[(name, factor)]):
        res = sim('--params', 'config/eha.yaml', '--rate', '1000', '--case', str(case),
                  '--set', f'eha_sim.{name}={value!r}')
        assert res['stable'], res
        assert res['rms_e1_m'] <= 1.5 * today_um * 1e-6, (case, today_um, res)
        assert res['saturation_s'] == 0.0, res


def test_check_flags_paper_gains_at_1khz() -> None:
    proc = check('config/paper.yaml', '--rate', '1000', '--delay', '1')
    assert proc.returncode == 1, proc.stderr
    res = json.loads(proc.stdout)
    assert res['spectral_radius_nominal'] == pytest.approx(1.32, abs=0.02)
    assert not res['stable']


@pytest.mark.slow
def test_check_passes_default_design() -> None:
    proc = check('config/eha.yaml', '--rate', '1000', '--delay', '1')
    assert proc.returncode == 0, proc.stdout
    res = json.loads(proc.stdout)
    assert res['spectral_radius_worst'] < 1.0 and res['spectral_radius_nominal'] < 1.0


def test_check_paper_gains_fine_at_50khz() -> None:
    assert check('config/paper.yaml', '--rate', '50000', '--delay', '0', '--points',
                 '3').returncode == 0
