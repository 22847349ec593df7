"""eha_recorder as a real process, fed through DDS by a real process that publishes the
contract's series topics as the plant and the controller do (test/rate_publisher.py)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

pytestmark = pytest.mark.ros

from recording_helpers import (  # noqa: E402
    Procs,
    bag_counts,
    bag_samples,
    free_domain,
    namespace,
    read_json_line,
    recorder_summary,
    ros_env,
    start_publisher,
    start_recorder,
)

SERIES = ('joint_state_series', 'applied_current', 'controller_state', 'sim/ground_truth')
ALL6 = ','.join(SERIES + ('valve_command', 'joint_states'))


def _default_batch() -> int:
    from eha_control.params import config_path, load_params

    return int(load_params(config_path('eha.yaml'))['eha_sim']['samples_per_message'])


#: the shipped configuration's samples per message, and 5 (the batching issue 12 measures)
BATCHES = sorted({_default_batch(), 5})


def _recorder(procs: Procs, env, ns: str, bag: Path, log: Path, batch: int, *params: str):
    """The recorder, told the run's samples per message (as eha run does through the
    params file and its overrides)."""
    return start_recorder(procs, env, ns, bag, log, 'match_timeout_s:=0.5',
                          f'overrides:=eha_sim.samples_per_message={batch}', *params)


def _stop(rec, log: Path) -> str:
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=20.0) == 0, log.read_text()[-3000:]
    return log.read_text()


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize('batch', BATCHES, ids=[f'M{m}' for m in BATCHES])
def test_every_published_sample_is_in_the_bag(tmp_path: Path, procs: Procs, batch: int):
    """3 s of series at M samples per message on four topics (plus the horizons and
    joint_states): every sample the publisher sent is in the bag, the report says the bag is
    complete against the plant's count and gives the recorder's lag."""
    from eha_control.analysis.report import write_report

    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', batch)
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', str(batch),
                          '--duration', '3.0', '--topics', ALL6, '--as-plant')
    assert read_json_line(pub, 40.0)['started']
    sent = read_json_line(pub, 30.0)
    assert pub.wait(timeout=10.0) == 0 and sent['acked']
    log = _stop(rec, tmp_path / 'rec.log')

    got = bag_samples(bag)
    counts = bag_counts(bag)
    print({'sent': sent, 'bag': {k: v[0] for k, v in got.items()}})
    for name in SERIES:
        topic = f'{ns}/{name}'
        assert sent['samples'][topic] == 3000
        assert got[topic][0] == 3000, (topic, got[topic][0])
        assert counts[topic] == sent['counts'][topic] == 3000 // batch
    for name in ('valve_command', 'joint_states'):
        assert counts[f'{ns}/{name}'] == sent['counts'][f'{ns}/{name}']
    summary = recorder_summary(bag)
    assert summary['missing_by_topic'] == dict.fromkeys(sorted(SERIES), 0)
    assert summary['samples_per_message'] == batch and summary['complete'] is True
    assert 'LOST' not in log and 'INCOMPLETE' not in log
    m = write_report(bag, tmp_path / 'report')
    assert m['bag_complete'] is True, (m['missing_by_topic'], m['samples_expected_source'])
    assert m['samples_expected'] == 3000
    lag = m['recorder_lag_s']
    assert lag['n'] == 4 * 3000 // batch
    assert 0.0 < lag['p50'] < 0.5 and lag['p50'] <= lag['p99'] <= lag['max'] < 5.0, lag
    # the recorder's own histogram (0.1 ms bins) agrees with the bag's receive times
    assert summary['lag_s']['max'] == pytest.approx(lag['max'], abs=1e-6)
    assert summary['lag_s']['p50'] == pytest.approx(lag['p50'], abs=2e-4)


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize('batch, stall_s', [
    (5, 1.5),
    # in two whole-suite runs (never alone, 4 of 4) the M = 1 publisher was held up for the
    # whole 0.6 s stall: a reliable writer of 1 000 messages a second waiting on a stopped
    # reader; not understood yet (issue 12 note), so not a pass/fail verdict for now
    pytest.param(1, 0.6, marks=pytest.mark.xfail(
        reason='M = 1 publisher held up by a stopped reader in whole-suite runs',
        strict=False)),
], ids=['M5-1.5s', 'M1-0.6s'])
def test_a_stalled_recorder_catches_up_and_loses_nothing(tmp_path: Path, procs: Procs,
                                                         batch: int, stall_s: float):
    """SIGSTOP the recorder mid-run for less than the writers' history covers (WRITER_DEPTH
    messages of M samples: 5 s at M = 5, 1 s at M = 1): its keep-all readers take the whole
    backlog when it runs again, nothing is lost, and the lag (the stall) is measured and
    warned about.  The publisher is not held up by the stalled reader."""
    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', batch)
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', str(batch),
                          '--duration', '4.0')
    read_json_line(pub, 40.0)
    time.sleep(1.0)
    os.kill(rec.pid, signal.SIGSTOP)
    time.sleep(stall_s)
    os.kill(rec.pid, signal.SIGCONT)
    sent = read_json_line(pub, 30.0)
    log = _stop(rec, tmp_path / 'rec.log')
    got = bag_samples(bag)
    assert {k: v[0] for k, v in got.items()} == sent['samples'], log[-2000:]
    assert sent['max_late_s'] < 0.5 * stall_s  # the plant side ran on meanwhile
    s = recorder_summary(bag)
    assert s['complete'] and not any(s['lost_messages_dds'].values())
    assert stall_s - 0.1 < s['lag_s']['max'] < stall_s + 1.0, s['lag_s']
    assert 'recorder lag' in log and 'LOST' not in log


@pytest.mark.realtime
@pytest.mark.slow
def test_keep_last_readers_lose_the_backlog_and_say_so(tmp_path: Path, procs: Procs):
    """The same stall with keep-last readers of 20 messages (issue 12's recorder kept the
    newest 1000): the burst after the stall overwrites what was not written yet.  The
    recorder says so at once (ERROR, counts by topic), on /diagnostics and in the bag, and
    the report counts the same loss by topic."""
    from eha_control.bag.run_data import load_run

    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', 1, 'queue_depth:=20')
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', '1',
                          '--duration', '4.0', '--as-plant')
    read_json_line(pub, 40.0)
    time.sleep(1.0)
    os.kill(rec.pid, signal.SIGSTOP)
    time.sleep(1.5)
    os.kill(rec.pid, signal.SIGCONT)
    sent = read_json_line(pub, 30.0)
    log = _stop(rec, tmp_path / 'rec.log')
    s = recorder_summary(bag)
    missing = {k: v for k, v in s['missing_by_topic'].items() if v}
    print({'missing': s['missing_by_topic'], 'dds': s['lost_messages_dds']})
    assert missing and not s['complete']
    # the ERROR while running: from a gap in the stamps or from DDS's lost-message event,
    # whichever the recorder saw first (one message per throttle period)
    assert re.search(r'eha_recorder\]: (SAMPLES|MESSAGES) LOST \(bag incomplete\)', log), log
    assert 'the bag is INCOMPLETE' in log and all(f'{k} {v}' in log for k, v in missing.items())
    run = load_run(bag)
    f = run.facts
    assert f['bag_complete'] is False and f['samples_expected'] == sent['samples_published']
    for name in SERIES:  # the report's count: every sample missing, from the plant's count
        assert f['missing_by_topic'][name] == 4000 - bag_samples(bag)[f'{ns}/{name}'][0]
        assert f['missing_by_topic'][name] >= s['missing_by_topic'][name]
    statuses = [kv for _rx, lvl, _n, hw, kv in _diagnostics(bag) if hw == 'eha_recorder'
                and lvl == 2]
    assert statuses, 'no ERROR status of the recorder on /diagnostics'


def _diagnostics(bag: Path) -> list:
    from eha_control.bag.run_data import _read_raw, decode

    raw, _ = _read_raw(bag, None)
    return decode(raw, 'eha_joint').diagnostics


@pytest.mark.realtime
@pytest.mark.slow
def test_a_gap_in_the_series_is_an_error_while_running_and_in_the_report(tmp_path: Path,
                                                                          procs: Procs):
    """A hole made by the publisher (the messages of samples 1000-1049 not sent): the
    recorder logs an ERROR while running and the report counts 50 missing on each series
    topic and shades the interval."""
    from eha_control.bag.run_data import load_run

    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', 5)
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', '5',
                          '--duration', '2.0', '--drop', '1000:1050', '--as-plant')
    read_json_line(pub, 40.0)
    sent = read_json_line(pub, 30.0)
    assert all(n == 1950 for n in sent['samples'].values()), sent
    log = _stop(rec, tmp_path / 'rec.log')
    assert 'SAMPLES LOST (bag incomplete): 50 samples missing' in log, log[-2000:]
    assert ('the bag is INCOMPLETE: 200 samples missing in the stamp sequences '
            '(applied_current 50, controller_state 50, joint_state_series 50, '
            'sim/ground_truth 50)') in log
    assert recorder_summary(bag)['missing_by_topic'] == dict.fromkeys(sorted(SERIES), 50)
    run = load_run(bag)
    assert run.facts['missing_by_topic'] == dict.fromkeys(SERIES, 50)
    assert run.facts['bag_complete'] is False and run.facts['samples_expected'] == 2000
    assert run.grid.missing_intervals == [pytest.approx((0.9995, 1.0495))]
    assert len(run.t) == 1950


def test_bag_reads_back_with_anyreader_mcap_and_rclpy(tmp_path: Path, procs: Procs):
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from trajectory_msgs.msg import JointTrajectory

    from eha_msgs_py import contract as c
    from eha_msgs_py.cdr import read_state_series_cdr

    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', 5, 'chunk_bytes:=4096')
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', '5',
                          '--duration', '0.5', '--topics', 'joint_state_series,controller_state')
    read_json_line(pub, 40.0)
    sent = read_json_line(pub, 30.0)
    _stop(rec, tmp_path / 'rec.log')
    assert (bag / 'metadata.yaml').is_file() and (bag / 'bag.mcap').is_file()

    # rosbags AnyReader + rclpy deserialization: the publisher's samples, 5 per message
    with AnyReader([bag]) as reader:
        conns = {x.topic: x for x in reader.connections}
        js = conns[f'{ns}/joint_state_series']
        assert js.msgtype == 'trajectory_msgs/msg/JointTrajectory'
        assert js.ext.offered_qos_profiles[0].depth == c.JOINT_STATE_SERIES.depth
        stamps = []
        for _, _, raw in reader.messages(connections=[js]):
            msg = deserialize_message(raw, JointTrajectory)
            assert len(msg.points) == 5 and list(msg.joint_names) == ['eha_joint']
            stamps += [s for s, *_ in read_state_series_cdr(bytes(raw), 'eha_joint')]
    assert len(stamps) == sent['samples'][f'{ns}/joint_state_series'] == 500
    assert stamps[0] == sent['first_stamp_ns']
    assert all(b - a == 1_000_000 for a, b in zip(stamps, stamps[1:]))

    # the mcap reader: indexed summary, ros2msg schemas embedded, cdr messages
    with (bag / 'bag.mcap').open('rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(bag_counts(bag).values())
        assert len(summary.chunk_indexes) > 1  # small chunks
        names = {s.name for s in summary.schemas.values()}
        assert 'trajectory_msgs/msg/JointTrajectory' in names
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg' and 'std_msgs/Header header' in \
                schema.data.decode()
        n = 0
        for _, _channel, message in reader.iter_messages(topics=[f'{ns}/controller_state']):
            msg = deserialize_message(message.data, JointTrajectory)
            assert list(msg.joint_names) == [n for n, _ in c.CONTROLLER_SIGNALS]
            n += 1
        assert n == sent['counts'][f'{ns}/controller_state'] == 100


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_mid_run_leaves_a_complete_bag(tmp_path: Path, procs: Procs, sig: int):
    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = _recorder(procs, env, ns, bag, tmp_path / 'rec.log', 5)
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', '5', '--forever',
                          '--topics', 'joint_state_series,valve_command,controller_state')
    read_json_line(pub, 40.0)
    time.sleep(1.5)
    rec.send_signal(sig)  # mid-run: the publisher keeps going
    assert rec.wait(timeout=15.0) == 0, (tmp_path / 'rec.log').read_text()
    pub.send_signal(signal.SIGINT)
    sent = read_json_line(pub, 15.0)
    counts = bag_counts(bag)
    assert counts.pop('/diagnostics') >= 1  # the recorder's own status
    assert set(counts) == set(sent['counts'])
    for topic, n in counts.items():
        assert 100 < n < sent['counts'][topic]
    for topic, (n, stamps) in bag_samples(bag).items():
        # everything received in the recording window is there: no hole in the sequence
        assert all(b - a == 5_000_000 for a, b in zip(stamps, stamps[1:])), topic
        assert n == 5 * len(stamps)
    assert 'closed' in (tmp_path / 'rec.log').read_text()


def test_recorder_takes_the_realtime_priority_it_is_given(tmp_path: Path):
    """``realtime_priority`` puts every thread of the recorder under SCHED_FIFO (eha run
    sets it below the loop nodes'), and the bag says what it ran under.  Where the host
    refuses SCHED_FIFO the recorder warns and records on under normal scheduling."""
    bag = tmp_path / 'bag'
    p = subprocess.Popen([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                          '-p', f'output_dir:={bag}', '-p', 'realtime_priority:=3',
                          '-p', 'stop_after_s:=3.0', '-p', 'match_timeout_s:=0.2'],
                         env=ros_env(free_domain()), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        seen: dict[int, tuple[int, int]] = {}  #: the last full look at every thread
        end = time.monotonic() + 2.5
        while time.monotonic() < end and p.poll() is None:
            time.sleep(0.1)
            look = {}
            try:
                for tid in map(int, os.listdir(f'/proc/{p.pid}/task')):
                    look[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
            except OSError:  # a thread (or the process) ended while we looked
                continue
            seen = look
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out
    ran = recorder_summary(bag)['scheduling']
    if 'SCHED_FIFO refused' in out:  # a host without CAP_SYS_NICE / rtprio
        assert ran == 'SCHED_OTHER' and recorder_summary(bag)['realtime_priority_applied'] == 0
        return
    assert 'realtime_priority: ' in out and 'threads under SCHED_FIFO 3' in out, out
    assert ran == 'SCHED_FIFO 3'
    assert len(seen) > 3  # the executor thread and the DDS threads
    assert set(seen.values()) == {(os.SCHED_FIFO, 3)}, seen


@pytest.mark.slow
@pytest.mark.parametrize('extra, delay, seed',
                         [((), None, 0), (('--delay', '2', '--seed', '4'), 2, 4)],
                         ids=['defaults', 'delay-2-seed-4'])
def test_eha_run_records_and_reports_a_lockstep_run_matching_offline(tmp_path: Path, extra,
                                                                     delay, seed):
    """``eha run`` starts the recorder too; its report of the bag equals ``eha sim``, with
    the run's overrides (stored in the bag) applied, and the bag is complete."""
    from eha_control.analysis.offline import simulate
    from eha_control.params import config_path, load_params

    env = ros_env(free_domain())
    bag = tmp_path / 'bag'
    p = subprocess.run(
        [sys.executable, '-m', 'eha_control.cli.main', 'run', '--mode', 'lockstep', '--duration',
         '0.5', '--bag', str(bag), '--json', '--log-dir', str(tmp_path / 'logs'), *extra],
        env=env, capture_output=True, text=True, timeout=150, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout)
    assert result['bag'] == str(bag)
    assert f'recording to {bag}' in p.stderr and 'figure' in p.stderr
    m = json.loads(Path(result['report_json']).read_text())
    assert Path(result['report_png']).is_file()
    assert m['bag_intact'] and m['mode'].startswith('lockstep')
    assert m['bag_complete'] is True, (m['missing_by_topic'], m['samples_expected_source'])
    assert result['bag_complete'] is True and result['missing_by_topic'] == m['missing_by_topic']
    assert result['recorder_lag_s'] is None  # lockstep: simulated-time stamps
    values = load_params(config_path('eha.yaml'))
    values['eha_sim']['seed'] = seed
    if delay is None:  # the file's deadline
        delay = values['eha_sim']['command_delay']
    values['eha_sim']['command_delay'] = values['eha_controller']['delay_comp'] = delay
    offline = simulate(values, 0.5, delay=delay).metrics
    if extra:
        assert 'eha_sim.command_delay=2' in m['params_source'], m['params_source']
    assert m['samples'] == offline['samples'] == m['samples_expected']
    assert m['rms_e1_m'] == pytest.approx(offline['rms_e1_m'], rel=1e-6)
    assert m['peak_abs_u_A'] == pytest.approx(offline['peak_abs_u_A'], rel=1e-6)
    # eha run's writers wait for the recorder's readers (wait_for_readers): it subscribes to
    # everything at once (defer_ground_truth false), and the bag is still complete (above)
    log = (tmp_path / 'logs' / 'eha_recorder.log').read_text()
    assert 'subscribed to sim/ground_truth' not in log, log[-2000:]


def test_ground_truth_subscription_waits_for_the_loop_topics_then_times_out(tmp_path: Path):
    """Alone (no loop publishers) the recorder holds its sim/ground_truth subscription back
    until ``match_timeout_s`` and says which topics had no publisher; it then records."""
    p = subprocess.Popen([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                          '-p', f'output_dir:={tmp_path / "bag"}', '-p', 'match_timeout_s:=0.5',
                          '-p', 'stop_after_s:=1.5'], env=ros_env(free_domain()),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    line = next(ln for ln in out.splitlines() if 'subscribed to sim/ground_truth' in ln)
    assert 'after 0.5 s without a publisher on joint_state_series, valve_command' in line, line
    assert (tmp_path / 'bag' / 'metadata.yaml').is_file()


@pytest.mark.parametrize('param, text', [
    ('chunk_bytes:=5', 'eha_recorder.chunk_bytes = 5 is not allowed: expected int in [1024'),
    ('topics:=[nope]', "unknown topic(s) ['nope']"),
    ('queue_depth:=-1', 'eha_recorder.queue_depth = -1 is not allowed'),
    ('params_file:=/no/such.yaml', 'parameter eha_recorder.params_file'),
])
def test_bad_parameter_is_a_fatal_start_up_error(tmp_path: Path, param: str, text: str):
    p = subprocess.run([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                        '-p', f'output_dir:={tmp_path / "bag"}', '-p', param],
                       env=ros_env(free_domain()), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2, p.stderr
    assert 'invalid configuration' in p.stderr and text in p.stderr, p.stderr
    assert not (tmp_path / 'bag').exists()


def test_existing_output_dir_is_refused(tmp_path: Path):
    (tmp_path / 'bag').mkdir()
    p = subprocess.run([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                        '-p', f'output_dir:={tmp_path / "bag"}'],
                       env=ros_env(free_domain()), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and 'eha_recorder.output_dir' in p.stderr
