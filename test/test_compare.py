"""eha compare: ripple definition, PID tuning rule, same seeds per row, table/JSON/figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from eha_control.analysis.compare import pid_tuning, ripple, rows
from eha_control.cli.compare import main
from eha_control.core.model import EHAParams
from eha_control.analysis.offline import simulate
from eha_control.params import load_params

CONFIG = Path(__file__).resolve().parent.parent / 'config'


def test_ripple_removes_the_motion_and_keeps_the_noise() -> None:
    t = np.arange(0, 2.0, 1e-3)
    motion = 0.015 * np.sin(2 * np.pi * t) + 0.003 * np.sin(2 * np.pi * 5 * t)
    assert ripple(t, motion) < 5e-3 * 0.003  # harmonics up to 5 Hz pass the 10 ms window
    noise = np.random.default_rng(0).normal(0.0, 2.0, t.size)
    k = 11  # 10 ms at 1 kHz, made odd
    assert ripple(t, motion + noise) == pytest.approx(2.0 * math.sqrt(1 - 1 / k), rel=0.05)
    assert ripple(t, np.full(t.size, np.nan)) is None


def test_pid_tuning_rule_branches() -> None:
    p = EHAParams()
    w, z = pid_tuning(p, 50000.0)
    assert (w, z) == (pytest.approx(p.hydraulic_frequency / 20.0), 0.7)
    w, z = pid_tuning(p, 1000.0)
    assert w == pytest.approx(2 * math.pi * 1000.0 / 200.0)
    assert z == pytest.approx(p.beta / (2 * p.hydraulic_frequency))


def test_rows_are_the_five_controllers() -> None:
    params = load_params(CONFIG / 'eha.yaml')
    r = rows(params, 10.0, None, pid_overridden=False)
    assert [ov['controller'] for _, ov in r] == ['flatness_observer', 'flatness', 'dob', 'dob',
                                                'pid']
    assert r[2][1]['dob_bandwidth'] == 10.0
    assert r[3][1]['dob_bandwidth'] == pytest.approx(math.pi * 1000.0)  # Nyquist
    assert 'pid_bandwidth' not in rows(params, 10.0, 500.0, pid_overridden=True)[4][1]


@pytest.fixture(scope='module')
def compare_json(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, Path]:
    out = tmp_path_factory.mktemp('compare')
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(['--params', str(CONFIG / 'eha.yaml'), '--cases', '1,2', '--seeds', '2',
                   '--duration', '0.6', '--out', str(out), '--json'])
    return rc, json.loads(buf.getvalue()), out


@pytest.mark.slow
def test_json_rows_and_figures(compare_json: tuple[int, dict, Path]) -> None:
    rc, doc, out = compare_json
    # every controller of the table is stable on the nominal eha.yaml plant at 1 kHz (the
    # README's table: 4.4-8.8 um RMS); before, rc == (0 if all_stable else 1) passed for a
    # table of unstable rows too
    assert doc['all_stable'] and all(r['stable'] and r['stable_fraction'] == 1.0
                                     for r in doc['rows']), doc['rows']
    assert rc == 0
    # the delay defaults to the file's delay_comp (its loop timing)
    assert doc['rate_hz'] == 1000.0 and doc['seeds'] == [0, 1]
    assert doc['delay'] == doc['delay_comp'] == 4
    assert len(doc['rows']) == 10
    for row in doc['rows']:
        for key in ('controller', 'case', 'label', 'stable', 'stable_fraction', 'rms_e1_m',
                    'max_abs_e1_m', 'peak_abs_u_A', 'rms_u_A', 'u_ripple_A', 'p_ripple_Pa',
                    'rms_e1_m_std', 'rms_e1_m_min', 'rms_e1_m_max'):
            assert key in row
        assert len(row['per_seed']) == 2
        if row['stable']:
            assert row['rms_e1_m_min'] <= row['rms_e1_m'] <= row['rms_e1_m_max']
            assert row['rms_e1_m'] <= row['max_abs_e1_m']
    assert sorted(Path(p).name for p in doc['figures']) == ['compare_case1.png',
                                                          'compare_case2.png']
    for p in doc['figures']:
        assert Path(p).parent == out and Path(p).stat().st_size > 10_000


@pytest.mark.slow
def test_rows_share_the_seeds_of_offline_simulate(compare_json: tuple[int, dict, Path]) -> None:
    """A row's seed-1 run is exactly offline.simulate with that controller and seed."""
    _, doc, _ = compare_json
    row = next(r for r in doc['rows'] if r['case'] == 2 and r['controller'] == 'dob'
               and r['dob_bandwidth'] == 10.0)
    params = load_params(CONFIG / 'eha.yaml')
    params['eha_sim'].update(load_case=2, seed=1)
    params['eha_controller'].update(controller='dob', dob_bandwidth=10.0)
    m = simulate(params, 0.6, doc['delay']).metrics
    seed1 = next(s for s in row['per_seed'] if s['seed'] == 1)
    assert seed1['rms_e1_m'] == m['rms_e1_m']
    assert seed1['peak_abs_u_A'] == m['peak_abs_u_A']


def test_markdown_table(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc = main(['--params', str(CONFIG / 'eha.yaml'), '--cases', '1', '--seeds', '1',
               '--duration', '0.3', '--no-plot', '--out', str(tmp_path)])
    text = capsys.readouterr().out
    table = [ln for ln in text.splitlines() if ln.startswith('|')]
    assert len(table) == 2 + 5
    assert 'RMS e1 [um]' in table[0] and 'p ripple [kPa]' in table[0]
    assert rc == 0  # (every row stable on the nominal plant; 1 would mean one is not)
    assert not list(tmp_path.iterdir())  # --no-plot


def test_bad_usage(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(['--cases', '3'])
    assert exc.value.code == 2
    assert main(['--params', str(CONFIG / 'eha.yaml'), '--set',
                 'eha_controller.dob_bandwidth=-5.0']) == 2
    assert 'dob_bandwidth' in capsys.readouterr().err
