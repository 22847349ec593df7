"""The nodes' small pure helpers, without DDS: reference look-up and extrapolation, the RTT
histogram, descriptor conversion, ``--ros-args`` parsing and the bring-up's ``-p`` rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip('rclpy')

from eha_control import params as P  # noqa: E402
from eha_control.cli.bringup import (  # noqa: E402
    RECORDER_NICE, REFERENCE_NICE, choose_domain_id, domain_in_use, process_specs, ros_arg)
from eha_control.core.controller_loop import ReferenceBuffer  # noqa: E402
from eha_control.core.reference import PaperSine  # noqa: E402
from eha_control.ros.parameters import descriptor, param_sources  # noqa: E402
from eha_control.ros.runtime import Throttle  # noqa: E402
from eha_sim.plant_loop import RttHistogram  # noqa: E402
from eha_msgs_py import cdr  # noqa: E402

DT = 1_000_000


def _buffer(ref, start, n):
    buf = ReferenceBuffer(keep_ns=50 * DT)
    buf.add([((start + i) * DT, ref.sample((start + i) * 1e-3)) for i in range(n)])
    return buf


def test_exact_points_are_used_as_is():
    ref = PaperSine()
    buf = _buffer(ref, 100, 20)
    assert buf.at(105 * DT, extrapolate=False) == ref.sample(105 * 1e-3)


def test_off_grid_is_taylor_from_the_point_before():
    ref = PaperSine()
    buf = _buffer(ref, 100, 20)
    t_ns = 110 * DT + 400_000
    got = np.array(buf.at(t_ns, extrapolate=False))
    want = np.array(ref.sample(t_ns * 1e-9))
    # third order in position; the jerk is held, so the higher derivatives are coarser
    np.testing.assert_allclose(got[:2], want[:2], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(got[2:], want[2:], rtol=1e-2)
    # beyond the newest point: only when extrapolation is allowed (realtime)
    assert buf.at(125 * DT, extrapolate=False) is None
    np.testing.assert_allclose(buf.at(120 * DT, extrapolate=True)[:2], ref.sample(0.120)[:2],
                               rtol=1e-6, atol=1e-9)
    assert buf.at(99 * DT, extrapolate=True) is None  # nothing at or before
    assert buf.earliest() == (100 * DT, ref.sample(0.100))


def test_buffer_stays_bounded():
    ref = PaperSine()
    buf = ReferenceBuffer(keep_ns=50 * DT)
    for j in range(0, 5000, 10):
        buf.add([((j + i) * DT, ref.sample((j + i) * 1e-3)) for i in range(20)])
        buf.prune(0)  # no states at all: the newest points still bound it
    assert len(buf.points) == len(buf.times) < 200
    assert buf.times == sorted(buf.times)


def test_rtt_percentiles():
    h = RttHistogram()
    assert h.percentile(0.5) is None
    for us in range(1, 1001):
        h.add(us * 1000)
    assert h.percentile(0.5) == pytest.approx(501e-6)
    assert h.percentile(0.99) == pytest.approx(991e-6)
    h.add(int(2e9))  # beyond the histogram: counted, max kept
    assert h.percentile(1.0) == pytest.approx(2.0)


def test_descriptors_carry_ranges_units_and_read_only():
    specs = P.SCHEMA['eha_controller']
    d = descriptor('K1', specs['K1'])
    assert d.floating_point_range[0].from_value == 0.0
    assert math.isfinite(d.floating_point_range[0].to_value)
    assert '[1/s]' in d.description and '(0, inf]' in d.description
    d = descriptor('mu', specs['mu'])
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value,
            d.integer_range[0].step) == (1, 15, 2)
    assert descriptor('rate_hz', specs['rate_hz']).read_only
    assert not descriptor('design', specs['design']).floating_point_range


def test_param_sources():
    files, cli = param_sources(['prog', '--ros-args', '--params-file', 'a.yaml', '-p',
                                'eha_sim:seed:=3', '--param', 'noise:=false', '--', '-p',
                                'x:=1'])
    assert files == ['a.yaml']
    assert cli == {'seed': '-p eha_sim:seed:=3', 'noise': '-p noise:=false'}


def test_ros_arg_keeps_types():
    assert ros_arg('eha_controller', 'K1', 100.0) == ['-p', 'eha_controller:K1:=100.0']
    assert ros_arg('eha_sim', 'max_step', 1e-5) == ['-p', 'eha_sim:max_step:=1e-05']
    assert ros_arg('eha_sim', 'noise', False) == ['-p', 'eha_sim:noise:=false']
    assert ros_arg('eha_sim', 'seed', 7) == ['-p', 'eha_sim:seed:=7']


def test_process_specs(tmp_path):
    specs = process_specs({'eha_controller': {'K1': 150.0}, 'eha_sim': {}}, lockstep=True,
                          duration=2.0, summary_file=tmp_path / 's.json')
    assert [s.name for s in specs] == ['eha_sim', 'eha_controller', 'eha_reference']
    cmd = specs[1].command(tmp_path / 'p.yaml')
    assert cmd[cmd.index('--ros-args'):][:3] == ['--ros-args', '--params-file',
                                                str(tmp_path / 'p.yaml')]
    assert 'eha_controller:K1:=150.0' in cmd and 'eha_controller:use_sim_time:=true' in cmd
    sim = ' '.join(specs[0].ros_args)
    assert 'eha_sim:duration:=2.0' in sim and 'eha_sim:wait_for_subscribers:=1' in sim
    # the observers yield the CPU to the loop's plant and controller
    assert [s.nice for s in specs] == [0, 0, REFERENCE_NICE] and REFERENCE_NICE > 0
    rec = process_specs({}, lockstep=False, duration=1.0, summary_file=tmp_path / 's',
                        record=tmp_path / 'bag', params_file=tmp_path / 'p.yaml')
    assert {s.name: s.nice for s in rec}['eha_recorder'] == RECORDER_NICE > REFERENCE_NICE


def test_process_specs_one_process_and_priority(tmp_path):
    specs = process_specs({'eha_controller': {'K1': 150.0}, 'eha_sim': {'seed': 4}},
                          lockstep=False, duration=2.0, summary_file=tmp_path / 's.json',
                          one_process=True, realtime_priority=30)
    assert [s.name for s in specs] == ['eha_composed']
    args = ' '.join(specs[0].command(tmp_path / 'p.yaml'))
    for text in ('eha_controller:K1:=150.0', 'eha_sim:seed:=4', 'eha_sim:duration:=2.0',
                 'eha_reference:use_sim_time:=false', 'eha_sim:realtime_priority:=30',
                 'eha_controller:realtime_priority:=30'):
        assert text in args, text
    assert 'eha_reference:realtime_priority' not in args  # not a parameter of that node
    with_rec = process_specs({}, lockstep=False, duration=1.0, summary_file=tmp_path / 's',
                             one_process=True, record=tmp_path / 'bag',
                             params_file=tmp_path / 'p.yaml')
    assert [s.name for s in with_rec] == ['eha_composed', 'eha_recorder']
    assert [s.nice for s in with_rec] == [0, RECORDER_NICE]
    with pytest.raises(ValueError, match='one_process needs the simulated plant'):
        process_specs({}, lockstep=False, duration=1.0, summary_file=tmp_path / 's',
                      one_process=True, plant='emulator')


def test_domain_and_throttle():
    assert 1 <= choose_domain_id() <= 100
    # RTPS: domain d's ports are 7400 + 250 d ... + 249 (discovery and user traffic)
    assert domain_in_use(0, {7400}) and not domain_in_use(0, {7650})
    assert domain_in_use(1, {7650}) and domain_in_use(1, {7899}) and not domain_in_use(1, {7900})
    assert not domain_in_use(22, set())
    th = Throttle(10.0)
    assert th('a') and not th('a') and th('b')


def test_cdr_readers_match_the_message_readers():
    import random

    from rclpy.serialization import serialize_message

    from eha_msgs_py import contract as C

    st = C.make_state_series(123_456_789_012, DT, 'eha_joint', [(0.01, -0.2, 55.5),
                                                                  (0.02, -0.1, 56.0)])
    st.header.frame_id = 'base'
    assert cdr.read_state_series_cdr(serialize_message(st), 'eha_joint') == [
        (123_456_789_012, 0.01, -0.2, 55.5), (123_456_789_012 + DT, 0.02, -0.1, 56.0)]
    cmd = C.make_horizon(5_000_000, 'eha_joint', [(DT, 0.0123), (2 * DT, 0.0124)], 'me')
    assert cdr.read_horizon_cdr(serialize_message(cmd), 'eha_joint') == (
        5_000_000, 'me', [(5_000_000 + DT, 0.0123), (5_000_000 + 2 * DT, 0.0124)])
    rng = random.Random(1)
    ref = C.make_reference(10**12 + 7, DT, 'eha_joint',
                           [tuple(rng.uniform(-1, 1) for _ in range(4)) for _ in range(20)])
    assert cdr.read_reference_cdr(serialize_message(ref), 'eha_joint') == C.read_reference(
        ref, 'eha_joint')
    ref.joint_names = ['other', 'eha_joint']  # two joints: the right column is picked
    for pt in ref.points:
        pt.positions, pt.velocities = [9.0, pt.positions[0]], [9.0, pt.velocities[0]]
        pt.accelerations, pt.effort = [9.0, pt.accelerations[0]], [9.0, pt.effort[0]]
    assert cdr.read_reference_cdr(serialize_message(ref), 'eha_joint') == C.read_reference(
        ref, 'eha_joint')
    for bad in (C.make_state_series(1, DT, 'other', [(0.0, 0.0, 0.0)]),
                C.make_state_series(1, DT, 'eha_joint', [(math.nan, 0.0, 0.0)])):
        with pytest.raises(C.ContractError):
            cdr.read_state_series_cdr(serialize_message(bad), 'eha_joint')
    with pytest.raises(C.ContractError):
        cdr.read_reference_cdr(serialize_message(ref)[:100], 'eha_joint')


@pytest.mark.parametrize('seed', range(5))
def test_histogram_percentiles_equal_the_cumulative_sum(seed):
    """``Histogram.percentile`` (coarse counts, then one group of bins) gives what a search
    of the cumulative counts gives, at every quantile and at the edges: empty groups, the
    last fine bin, the overflow bin."""
    import random

    import numpy as np

    from eha_control.bag.ledger import LagHistogram

    rng = random.Random(seed)
    for h in (RttHistogram(), LagHistogram()):
        top = h.bins * h.bin_ns
        for v in [rng.choice([rng.randrange(0, 3_000_000), rng.randrange(0, 2 * top),
                              top - 1, top, -5]) for _ in range(rng.randrange(1, 400))]:
            h.add(v)
        cum = np.cumsum(np.frombuffer(h.counts, dtype=np.int64))
        for q in (0.0, 1e-6, 0.01, 0.5, 0.9, 0.99, 1.0, rng.random()):
            i = int(np.searchsorted(cum, q * h.n))
            want = (h.max_ns * 1e-9 if i >= h.bins
                    else min((i + 1) * h.bin_ns, h.max_ns) * 1e-9)
            assert h.percentile(q) == want, (q, h.percentile(q), want)
