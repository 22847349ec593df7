"""``eha run``'s CPU figures: the window starts at the plant's first publish, even when the
run ended before its first ``/diagnostics`` reached ``eha run`` (a 1 s bench phase)."""

from __future__ import annotations

import pytest

from eha_control.cli.run import Supervision, _cpu


def _sup(t_first=None):
    sup = Supervision()
    # 0.1 s snapshots: the controller burns 0.05 CPU s per 0.1 s from t = 10.0 on
    for i in range(12):
        t = 10.0 + 0.1 * i
        sup.cpu_trace.append((t, {'eha_controller': 1.0 + 0.05 * i, 'eha_run': 0.5}))
    if t_first is not None:
        sup.t_first, sup.cpu_first = sup.cpu_trace[int(round((t_first - 10.0) / 0.1))]
    sup.t_end, sup.cpu_end = 11.1, {'eha_controller': 1.0 + 0.05 * 11, 'eha_run': 0.5}
    return sup


def test_the_window_starts_at_the_plant_first_publish_though_no_sample_was_seen():
    # the run ended before eha run saw a sample: no t_first, yet the plant's clock places it
    out = _cpu(_sup(t_first=None), {}, int(10.25e9))
    # the snapshot at or before 10.25 s is 10.2 s: 0.45 CPU s over 0.9 s wall
    assert out['wall_s'] == pytest.approx(0.9)
    assert out['cpu_percent']['eha_controller'] == pytest.approx(50.0)
    assert out['cpu_percent']['eha_run'] == pytest.approx(0.0)


def test_a_late_diagnostics_does_not_shorten_the_window():
    # eha run saw the first sample at 10.8 s; the plant published it at 10.0 s
    out = _cpu(_sup(t_first=10.8), {}, int(10.0e9))
    assert out['wall_s'] == pytest.approx(1.1)
    assert out['cpu_percent']['eha_controller'] == pytest.approx(50.0)


def test_without_the_plant_clock_the_seen_sample_starts_the_window():
    # the control side of two hosts: the plant's monotonic clock is another host's, so
    # eha run passes no first_ns
    out = _cpu(_sup(t_first=10.5), {}, None)
    assert out['wall_s'] == pytest.approx(0.6)
    assert out['cpu_percent']['eha_controller'] == pytest.approx(50.0)
    # nothing seen and no plant clock: no figure, rather than a wrong one
    out = _cpu(_sup(t_first=None), {}, None)
    assert out['cpu_percent']['eha_controller'] is None and out['cpu_percent_total'] is None
