"""eha report on bags written from an offline closed-loop run with the contract's own CDR
writers (test/run_bags.py): lockstep, realtime and hardware bags, intact, truncated
(SIGKILL'd) and with holes, at one and at several samples per message.  No ROS processes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rosbags')

from eha_control.analysis import plots, report  # noqa: E402
from eha_control.bag import run_data  # noqa: E402
from eha_control.cli.report import main as report_main  # noqa: E402
from eha_control.params import config_path  # noqa: E402
from run_bags import SERIES, write_run_bag  # noqa: E402


@pytest.fixture(scope='module')
def run(offline_run):
    """(the shared 0.6 s offline run of conftest.py, its params)."""
    return offline_run, offline_run.params


@pytest.fixture(scope='module')
def run5():
    """The same run at 5 samples per message, horizon 10 (the live loop's batching)."""
    from eha_control.analysis.offline import simulate
    from eha_control.params import load_params

    p = load_params(config_path('eha.yaml'))
    p['eha_sim'].update(samples_per_message=5, command_delay=1)
    p['eha_controller'].update(horizon=10, delay_comp=1)
    return simulate(p, duration=0.6, delay=1)


@pytest.fixture
def figures(monkeypatch):
    """The figures ``write_report`` builds (``plots.figure``'s return values)."""
    built = []
    real = plots.figure

    def spy(*args, **kwargs):
        fig = real(*args, **kwargs)
        built.append(fig)
        return fig

    monkeypatch.setattr(plots, 'figure', spy)
    return built


def _sources(res) -> dict[str, int]:
    from eha_msgs_py.contract import SOURCE_CODES

    return {n: int(np.sum(res.source == i)) for i, n in enumerate(SOURCE_CODES)}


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
    assert m['bag_complete'] is True and 'final' in m['samples_expected_source']
    assert m['missing_by_topic'] == dict.fromkeys(SERIES, 0)
    assert m['samples_expected'] == len(res.t)
    assert m['sources'] == _sources(res)
    assert m['gaps']['missing_samples'] == 0
    assert m['gaps']['late_commands'] is None  # lockstep: the sim waits for every command
    assert m['latency_stamp_to_command_s'] is None  # simulated-time stamps
    assert m['recorder_lag_s'] is None and m['recorder_lag_ok'] is None
    assert m['latency_state_to_command_s']['p50'] == pytest.approx(0.199e-3)
    assert m['loop_rate_hz'] == pytest.approx(1000.0)
    assert m['message_counts']['/joint_state_series'] == len(res.t)  # M = 1 here
    assert m['message_counts']['/clock'] == len(res.t)
    assert m['x1_source'].startswith('sim/ground_truth')
    saved = json.loads(Path(m['metrics_json']).read_text())
    assert saved['rms_e1_m'] == pytest.approx(m['rms_e1_m'])
    assert saved['missing_by_topic'] == m['missing_by_topic']
    png = Path(m['plot'])
    assert png.is_file() and png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_lockstep_bag_of_five_samples_per_message(tmp_path: Path, run5):
    """Messages of M = 5 samples read back sample by sample, equal to offline."""
    res = run5
    bag = write_run_bag(tmp_path / 'lock5', res)
    m = report.write_report(bag, tmp_path / 'out')
    assert m['samples_per_message_seen'] == 5
    assert m['message_counts']['/joint_state_series'] == math.ceil(len(res.t) / 5)
    assert m['samples'] == len(res.t) and m['bag_complete'] is True
    assert m['rms_e1_m'] == pytest.approx(res.metrics['rms_e1_m'], rel=1e-9)
    assert m['sources'] == _sources(res)


def test_realtime_bag_with_holes_counts_them_by_topic_and_shades_them(tmp_path: Path, run5,
                                                                       figures):
    """Messages lost on one topic: counted there only; the figure's lines are NaN over the
    hole (never a line across it) and each hole is one shaded span."""
    res = run5
    bag = write_run_bag(tmp_path / 'rt', res, mode='realtime', drop={100, 300},
                        drop_topics={'applied_current'}, late={199})
    m = report.write_report(bag, tmp_path / 'out')
    assert m['mode'] == 'realtime'
    assert m['missing_by_topic'] == {'joint_state_series': 0, 'applied_current': 10,
                                     'controller_state': 0, 'sim/ground_truth': 0}
    assert m['series']['applied_current']['gaps'] == 2
    assert m['series']['applied_current']['largest_gap_s'] == pytest.approx(5e-3)
    assert m['bag_complete'] is False
    assert m['gaps']['missing_samples'] == 10 and m['gaps']['late_commands'] == 1
    assert m['samples_used'] == len(res.t) - 10
    assert sum(m['sources'].values()) == len(res.t) - 10
    assert 'MISSING (shaded): applied_current 10' in figures[0]._suptitle.get_text()
    (fig,) = figures
    u_line = fig.axes[2].lines[0]  # panel (c): u
    y = np.asarray(u_line.get_ydata(), dtype=float)
    assert np.flatnonzero(np.isnan(y)).tolist() == [*range(100, 105), *range(300, 305)]
    assert np.all(np.isfinite(y[:100])) and np.all(np.isfinite(y[305:]))
    for ax in fig.axes:
        spans = [(p.get_x(), p.get_x() + p.get_width()) for p in ax.patches
                 if p.get_label() == plots.GAP_LABEL or p.get_hatch() == '//']
        assert spans == [pytest.approx((0.0995, 0.1045)), pytest.approx((0.2995, 0.3045))]
    lat = m['latency_stamp_to_command_s']
    assert lat['p50'] == pytest.approx(0.5e-3) and lat['max'] == pytest.approx(3.3e-3)
    assert m['rms_e1_m'] == pytest.approx(res.metrics['rms_e1_m'], rel=0.05)


def test_lost_tail_is_missing_at_the_end_against_the_plants_count(tmp_path: Path, run5):
    """A SIGKILL'd recorder loses the end of every topic: the plant's final count (its
    /diagnostics) shows it, and it is shaded at the end."""
    res = run5
    n = len(res.t)
    bag = write_run_bag(tmp_path / 'tail', res, mode='realtime', drop=set(range(500, n)))
    run = run_data.load_run(bag)
    f = run.facts
    assert f['samples_expected'] == n and f['samples_on_grid'] == n
    assert f['missing_by_topic'] == dict.fromkeys(SERIES, n - 500)
    assert f['bag_complete'] is False
    assert run.grid.missing_intervals == [pytest.approx((0.4995, (n - 1) * 1e-3 + 0.0005))]
    no_diag = write_run_bag(tmp_path / 'nodiag', res, mode='realtime', plant_diag=False,
                            drop=set(range(500, n)))
    g = run_data.load_run(no_diag).facts
    assert g['samples_expected'] is None and g['bag_complete'] is None
    assert g['missing_by_topic'] == dict.fromkeys(SERIES, 0)  # nothing says it was more
    assert 'unknown' in g['samples_expected_source']


def test_recorder_lag_percentiles_and_target(tmp_path: Path, run5):
    res = run5
    n_msgs = math.ceil(len(res.t) / 5)
    slow = {e: 120_000_000 for e in range(4, 5 * 40, 5)}  # 40 messages 120 ms late
    bag = write_run_bag(tmp_path / 'lag', res, mode='realtime', lag_ns=slow)
    m = run_data.load_run(bag).facts  # (the keys metrics.json takes as they are)
    lag = m['recorder_lag_s']
    assert lag['n'] == 4 * n_msgs  # every message of the 4 series topics
    assert lag['p50'] == pytest.approx(0.301e-3, abs=2e-6)
    assert lag['max'] == pytest.approx(0.120001, abs=2e-6)
    assert lag['p99'] > 0.05 and m['recorder_lag_ok'] is False
    assert m['recorder_lag_target_s'] == 0.05
    by = m['recorder_lag_by_topic_s']
    assert set(by) == set(SERIES) and all(v['n'] == n_msgs for v in by.values())
    fast = write_run_bag(tmp_path / 'fast', res, mode='realtime')
    assert run_data.load_run(fast).facts['recorder_lag_ok'] is True


@pytest.mark.slow
def test_the_runs_overrides_stored_in_the_bag_apply(tmp_path: Path, run):
    """``eha run --delay 2 --set ...`` records its overrides beside the params file; the
    report applies them: late means later than command_delay periods, limits as run."""
    res, _ = run
    bag = write_run_bag(tmp_path / 'rt2', res, mode='realtime', late={200, 201},
                        latency_ns={300: 1_200_000, 301: 1_200_000},
                        params_file=config_path('eha.yaml'),
                        overrides='eha_sim.command_delay=2;eha_sim.i_max=0.04;'
                                  'eha_sim.command_timeout=0.01;eha_sim.no_such=1')
    m = report.write_report(bag, tmp_path / 'out')
    assert m['gaps']['late_threshold_s'] == pytest.approx(2e-3)
    assert m['gaps']['late_commands'] == 2  # 3.3 ms late, not the 1.5 ms ones
    src = m['params_source']
    assert "the run's overrides eha_sim.command_delay=2, eha_sim.i_max=0.04" in src, src
    assert "override 'eha_sim.no_such=1' not applied" in src, src
    one = write_run_bag(tmp_path / 'rt1', res, mode='realtime', late={200, 201},
                        latency_ns={300: 1_200_000, 301: 1_200_000})
    assert report.write_report(one, tmp_path / 'out1')['gaps']['late_commands'] == 4


def test_hardware_bag_has_no_ground_truth_panels(tmp_path: Path, run, figures):
    res, _ = run
    bag = write_run_bag(tmp_path / 'hw', res, mode='hardware', ns='/arm')
    m = report.write_report(bag)
    assert m['mode'].startswith('hardware')
    assert m['x1_source'] == 'joint_state_series (measured)'
    assert m['mL_settle_s'] is None and m['case'] is None
    assert len(figures[0].axes) == 3  # panels (d), (e) left out
    assert m['contract_topics_found']['joint_state_series'] == '/arm/joint_state_series'
    assert 'sim/ground_truth' not in m['missing_by_topic'] and m['bag_complete'] is True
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
    # a cut bag is complete only if every sample survived (and the plant's count with them)
    assert m['bag_complete'] is (True if m['samples_used'] == len(res.t) else m['bag_complete'])
    if m['samples_used'] < len(res.t):
        assert m['bag_complete'] is not True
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
    bag = write_run_bag(tmp_path / 'b', res, mode='realtime', drop={50})
    # the bag of a stable run: exit 0 and stable, whatever it lost
    assert report_main([str(bag), '--json', '--out', str(tmp_path / 'o')]) == 0
    m = json.loads(capsys.readouterr().out)
    assert res.metrics['stable'] and m['stable']
    # every key of eha sim --json but the stroke samples, which no topic carries (the
    # plant's /diagnostics gives its contacts)
    assert set(res.metrics) - {'stroke_samples'} <= set(m)
    assert all(not (isinstance(v, float) and math.isnan(v)) for v in m.values())
    assert report_main([str(tmp_path / 'nope')]) == 2
    assert report_main([str(bag)]) == 0
    out = capsys.readouterr().out
    assert 'RMS e1' in out and 'figure:' in out
    assert 'bag INCOMPLETE: 601 samples' in out and 'missing joint_state_series 1' in out
    assert 'recorder lag p50/p99/max 0.3/0.3/0.3 ms (within the 50 ms target' in out


def test_report_without_matplotlib_skips_the_plot(tmp_path: Path, run, monkeypatch):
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
    with pytest.raises(ValueError, match='--ns'):
        run_data.match_topics(['/a/joint_state_series', '/b/joint_state_series'], None)
    assert run_data.match_topics(['/a/joint_state_series', '/b/joint_state_series'], 'b') == {
        'joint_state_series': '/b/joint_state_series'}
    m = report.write_report(bag, ns='a')
    assert m['samples_used'] == len(res.t)


def test_figure_breaks_every_line_at_nan_and_shades_each_gap():
    """``plots.figure`` on arrays with holes: the plotted data keep the NaN (matplotlib
    draws no segment to or from a NaN point) and every gap is one span on every panel."""
    pytest.importorskip('matplotlib')
    t = np.arange(100) * 1e-3
    x1 = np.sin(t)
    x1[20:30] = np.nan
    u = np.full(100, 0.01)
    u[60:61] = np.nan
    gaps = [(0.0195, 0.0295), (0.0595, 0.0605)]
    fig = plots.figure(t, x1, np.zeros(100), u, mL=np.ones(100), mL_hat=np.ones(100),
                       gaps=gaps)
    try:
        assert len(fig.axes) == 4
        for line in fig.axes[0].lines[:1] + fig.axes[1].lines[:1]:
            assert np.isnan(np.asarray(line.get_ydata(), float)[20:30]).all()
        assert np.isnan(np.asarray(fig.axes[2].lines[0].get_ydata(), float)[60])
        for ax in fig.axes:
            spans = [(p.get_x(), p.get_x() + p.get_width()) for p in ax.patches
                     if p.get_hatch() == '//']
            assert spans == [pytest.approx(g) for g in gaps]
        labels = fig.axes[0].get_legend_handles_labels()[1]
        assert labels.count(plots.GAP_LABEL) == 1
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
