"""eha report on bags built directly with rosbags' Writer from synthetic serialized messages:
an offline closed-loop run written as a lockstep, realtime or hardware bag, intact, truncated
(SIGKILL'd) and with holes.  No ROS processes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

pytest.importorskip('rosbags')

from eha_control.analysis import report  # noqa: E402
from eha_control.bag import run_data  # noqa: E402
from eha_control.cli.report import main as report_main  # noqa: E402
from eha_control.params import config_path  # noqa: E402
from run_bags import write_run_bag  # noqa: E402



@pytest.fixture(scope='module')
def run(offline_run):
    """(the shared 0.6 s offline run of conftest.py, its params)."""
    return offline_run, offline_run.params


def test_lockstep_bag_gives_the_offline_metrics(tmp_path: Path, run):
    res, _ = run
    bag = write_run_bag(tmp_path / 'lock', res, params_file=config_path('eha.yaml'))
    m = report.write_report(bag)
    for key in ('rms_e1_m', 'max_abs_e1_m', 'peak_abs_u_A', 'rms_u_A', 'saturation_s',
                'stable', 'samples'):
        want, got = res.metrics[key], m[key]
        if isinstance(want, float):
            assert got == pytest.approx(want, rel=1e-9, abs=1e-15), key
        else:
            assert got == want, key
    assert m['mL_settle_s'] == res.metrics['mL_settle_s']
    for key in ('mL_error_mean_N', 'mL_error_std_N'):
        assert res.metrics[key] is not None
        assert m[key] == pytest.approx(res.metrics[key], rel=1e-9, abs=1e-12), key
    assert m['mode'].startswith('lockstep')
    assert m['params_source'].startswith('bag custom_data')
    assert m['gaps']['missing_samples'] == 0
    assert m['gaps']['late_commands'] is None  # lockstep: the sim waits for every command
    assert m['latency_stamp_to_command_s'] is None  # simulated-time stamps
    assert m['latency_state_to_command_s']['p50'] == pytest.approx(0.2e-3)
    assert m['loop_rate_hz'] == pytest.approx(1000.0)
    assert m['message_counts']['/joint_states'] == len(res.t)
    assert m['message_counts']['/clock'] == len(res.t)
    assert m['x1_source'].startswith('sim/ground_truth')
    saved = json.loads(Path(m['metrics_json']).read_text())
    assert saved['rms_e1_m'] == pytest.approx(m['rms_e1_m'])
    png = Path(m['plot'])
    assert png.is_file() and png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_realtime_bag_with_holes_and_late_commands(tmp_path: Path, run):
    res, _ = run
    bag = write_run_bag(tmp_path / 'rt', res, mode='realtime', drop={100, 101, 102, 300},
                        late={200, 201})
    m = report.write_report(bag, tmp_path / 'out')
    assert m['mode'] == 'realtime'
    assert m['gaps']['missing_samples'] == 4
    assert m['gaps']['largest_gap_s'] == pytest.approx(4e-3)
    assert m['gaps']['late_commands'] == 2
    assert m['samples_used'] == len(res.t) - 4
    lat = m['latency_stamp_to_command_s']
    assert lat['p50'] == pytest.approx(0.25e-3) and lat['max'] == pytest.approx(3.05e-3)
    assert m['params_source'].startswith('package defaults')
    assert (tmp_path / 'out' / 'metrics.json').is_file()
    assert m['rms_e1_m'] == pytest.approx(res.metrics['rms_e1_m'], rel=0.05)


@pytest.mark.slow
def test_the_runs_overrides_stored_in_the_bag_apply(tmp_path: Path, run):
    """``eha run --delay 2 --set ...`` records its overrides beside the params file; the
    report applies them: late means later than command_delay periods, limits as run."""
    res, _ = run
    bag = write_run_bag(tmp_path / 'rt2', res, mode='realtime', late={200, 201},
                        latency_ns={300: 1_500_000, 301: 1_500_000},
                        params_file=config_path('eha.yaml'),
                        overrides='eha_sim.command_delay=2;eha_sim.i_max=0.04;'
                                  'eha_sim.command_timeout=0.01;eha_sim.no_such=1')
    m = report.write_report(bag, tmp_path / 'out')
    assert m['gaps']['late_threshold_s'] == pytest.approx(2e-3)
    assert m['gaps']['late_commands'] == 2  # 3 ms late, not the 1.5 ms ones
    src = m['params_source']
    assert "the run's overrides eha_sim.command_delay=2, eha_sim.i_max=0.04" in src, src
    assert "override 'eha_sim.no_such=1' not applied" in src, src
    one = write_run_bag(tmp_path / 'rt1', res, mode='realtime', late={200, 201},
                        latency_ns={300: 1_500_000, 301: 1_500_000})
    assert report.write_report(one, tmp_path / 'out1')['gaps']['late_commands'] == 4


def test_hardware_bag_has_no_ground_truth_panels(tmp_path: Path, run, monkeypatch):
    res, _ = run
    bag = write_run_bag(tmp_path / 'hw', res, mode='hardware', ns='/arm')
    calls = {}
    from eha_control.analysis import plots

    real = plots.paper_figure

    def spy(path, t, x1, x1d, u, mL=None, mL_hat=None, tau=None, tau_hat=None, **kw):
        calls.update(mL=mL, mL_hat=mL_hat, tau=tau, tau_hat=tau_hat)
        return real(path, t, x1, x1d, u, mL, mL_hat, tau, tau_hat, **kw)

    monkeypatch.setattr(plots, 'paper_figure', spy)
    m = report.write_report(bag)
    assert m['mode'].startswith('hardware')
    assert m['x1_source'] == 'joint_states (measured)'
    assert m['mL_settle_s'] is None and m['case'] is None
    assert all(v is None for v in calls.values())  # panels (d), (e) left out
    assert m['contract_topics_found']['joint_states'] == '/arm/joint_states'
    # x1 measured: the true error plus the position sensor noise (sigma = frac * range)
    p = res.params['eha_sim']
    sigma = p['position_noise_frac'] * p['position_range'] if p['noise'] else 0.0
    want = math.hypot(res.metrics['rms_e1_m'], sigma)
    assert m['rms_e1_m'] == pytest.approx(want, rel=0.2)


@pytest.mark.parametrize('frac', [0.0, 0.05, 0.3, 0.8, 0.999])
def test_truncated_bag_never_crashes_the_report(tmp_path: Path, run, frac: float):
    res, _ = run
    good = write_run_bag(tmp_path / 'good', res, chunk_bytes=4096)
    data = (good / 'good.mcap').read_bytes()
    bad = tmp_path / 'bad'
    bad.mkdir()
    (bad / 'bad.mcap').write_bytes(data[: int(len(data) * frac)])
    rc = report_main([str(bad), '--json'])
    m = json.loads((bad / 'report' / 'metrics.json').read_text())
    assert m['bag_intact'] is False
    assert m['samples_used'] <= len(res.t)
    # the run is stable (offline): what is left of it is too, and the exit code says so;
    # an empty remainder has nothing to judge, which is a failure (exit 1), not a pass
    assert res.metrics['stable']
    if m['samples_used'] > 0:
        assert m['stable'] and rc == 0, (rc, m)
    else:
        assert not m['stable'] and rc == 1, (rc, m)
    if frac >= 0.3:
        assert m['samples_used'] > 0 and m['plot']


@pytest.mark.slow
def test_report_cli_json_and_errors(tmp_path: Path, run, capsys: pytest.CaptureFixture[str]):
    res, _ = run
    bag = write_run_bag(tmp_path / 'b', res)
    # the intact bag of a stable run: exit 0 and stable (before: rc in (0, 1))
    assert report_main([str(bag), '--json', '--out', str(tmp_path / 'o')]) == 0
    m = json.loads(capsys.readouterr().out)
    assert res.metrics['stable'] and m['stable']
    assert set(res.metrics) <= set(m)
    assert all(not (isinstance(v, float) and math.isnan(v)) for v in m.values())
    assert report_main([str(tmp_path / 'nope')]) == 2
    assert report_main([str(bag)]) == 0
    out = capsys.readouterr().out
    assert 'RMS e1' in out and 'figure:' in out


def test_report_without_matplotlib_skips_the_plot(tmp_path: Path, run, monkeypatch):
    from eha_control.analysis import plots

    res, _ = run
    bag = write_run_bag(tmp_path / 'b', res)
    monkeypatch.setattr(plots, 'matplotlib_available', lambda: False)
    m = report.write_report(bag)
    assert m['plot'] is None and 'matplotlib' in m['plot_skipped']
    assert m['rms_e1_m'] is not None


def test_two_namespaces_need_ns(tmp_path: Path, run):
    res, _ = run
    bag = tmp_path / 'two'
    write_run_bag(bag, res, ns='/a')
    # a second run in another namespace, written into a copy next to it
    with pytest.raises(ValueError, match='--ns'):
        run_data.match_topics(['/a/joint_states', '/b/joint_states'], None)
    assert run_data.match_topics(['/a/joint_states', '/b/joint_states'], 'b') == {
        'joint_states': '/b/joint_states'}
    m = report.write_report(bag, ns='a')
    assert m['samples_used'] == len(res.t)
