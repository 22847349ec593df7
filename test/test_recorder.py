"""eha_recorder as a real process, fed by a real 1 kHz publisher process through DDS."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

pytestmark = pytest.mark.ros

from recording_helpers import (  # noqa: E402
    Procs,
    bag_counts,
    free_domain,
    namespace,
    read_json_line,
    ros_env,
    start_publisher,
    start_recorder,
)

TOPICS4 = 'joint_states,valve_command,applied_current,controller_state'


class _Topic:
    """A contract topic under a namespace (what an in-test reader subscribes to)."""

    def __init__(self, topic, ns: str) -> None:
        self.name, self.type, self.qos = f'{ns}/{topic.name}', topic.type, topic.qos


@pytest.mark.realtime
def test_every_message_at_1khz_on_four_topics_is_in_the_bag(tmp_path: Path, procs: Procs):
    """Every message the publisher sent is in the bag, or at least every one that a bare
    reader of the same topics and QoS received in the same run: the baseline of what this
    machine delivers at 4 kHz (before: exactly 3000 per topic, which a VM stall or another
    engineer's work can break for any reader, not only the recorder's)."""
    from eha_msgs_py import contract as c
    from ros_util import Listener

    class Baseline(Listener):
        DOMAINS = range(30, 50)
        NAME = 'eha_test_bare_reader'

    domain = free_domain()
    env, ns, bag = ros_env(domain), namespace(), tmp_path / 'bag'
    topics = [t for t in c.TOPICS if t.name in TOPICS4.split(',')]
    with Baseline(domain, [_Topic(t, ns) for t in topics], depth=5000) as bare:
        rec = start_recorder(procs, env, ns, bag, tmp_path / 'rec.log')
        pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--rate', '1000',
                              '--duration', '3.0', '--topics', TOPICS4, '--subscribers', '2')
        assert read_json_line(pub, 40.0) == {'started': True}
        sent = read_json_line(pub, 30.0)
        assert pub.wait(timeout=10.0) == 0
        time.sleep(0.5)  # (the bare reader drains its queue)
        got = {f'{ns}/{t.name}': len(bare.get(f'{ns}/{t.name}')) for t in topics}
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=15.0) == 0, (tmp_path / 'rec.log').read_text()

    counts = bag_counts(bag)
    expected = sent['counts']
    print({'sent': expected, 'bare_reader': got, 'bag': counts})
    assert all(n == 3000 for n in expected.values()), expected  # (it catches up after stalls)
    for topic, n in expected.items():
        assert got[topic] <= n, (topic, got, expected)
        assert counts.get(topic, 0) >= got[topic], (topic, counts, got)  # the recorder keeps up
        assert counts.get(topic, 0) <= n, (topic, counts, expected)
    assert 'recording 9 topics' in (tmp_path / 'rec.log').read_text()


def test_bag_reads_back_with_anyreader_mcap_and_rclpy(tmp_path: Path, procs: Procs):
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from sensor_msgs.msg import JointState

    from eha_msgs_py import contract as c

    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = start_recorder(procs, env, ns, bag, tmp_path / 'rec.log', 'chunk_bytes:=4096')
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--rate', '1000',
                          '--duration', '0.5', '--topics', 'joint_states,controller_state')
    read_json_line(pub, 40.0)
    sent = read_json_line(pub, 30.0)
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=15.0) == 0
    assert (bag / 'metadata.yaml').is_file() and (bag / 'bag.mcap').is_file()

    # rosbags AnyReader + rclpy deserialization: the stamps are the publisher's sequence
    with AnyReader([bag]) as reader:
        conns = {x.topic: x for x in reader.connections}
        js = conns[f'{ns}/joint_states']
        assert js.msgtype == 'sensor_msgs/msg/JointState'
        assert js.ext.offered_qos_profiles[0].depth == c.JOINT_STATES.depth
        stamps = []
        for _, _, raw in reader.messages(connections=[js]):
            msg = deserialize_message(raw, JointState)
            stamp, x1, _, _ = c.read_state(msg, 'eha_joint')
            stamps.append(stamp)
    assert len(stamps) == sent['counts'][f'{ns}/joint_states']
    assert stamps[0] == sent['first_stamp_ns']
    assert all(b - a == 1_000_000 for a, b in zip(stamps, stamps[1:]))

    # the mcap reader: indexed summary, ros2msg schemas embedded, cdr messages
    with (bag / 'bag.mcap').open('rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(sent['counts'].values())
        assert len(summary.chunk_indexes) > 1  # small chunks
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg'
            assert schema.name == 'sensor_msgs/msg/JointState'
            assert 'std_msgs/Header header' in schema.data.decode()
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
        n = 0
        for _, channel, message in reader.iter_messages(topics=[f'{ns}/controller_state']):
            msg = deserialize_message(message.data, JointState)
            assert list(msg.name) == [n for n, _ in c.CONTROLLER_SIGNALS]
            n += 1
        assert n == sent['counts'][f'{ns}/controller_state']


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_mid_run_leaves_a_complete_bag(tmp_path: Path, procs: Procs, sig: int):
    env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
    rec = start_recorder(procs, env, ns, bag, tmp_path / 'rec.log')
    pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--rate', '1000',
                          '--forever', '--topics', 'joint_states,valve_command,controller_state')
    read_json_line(pub, 40.0)
    time.sleep(1.5)
    rec.send_signal(sig)  # mid-run: the publisher keeps going
    assert rec.wait(timeout=15.0) == 0, (tmp_path / 'rec.log').read_text()
    pub.send_signal(signal.SIGINT)
    sent = read_json_line(pub, 15.0)

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag]) as reader:
        assert {c.topic for c in reader.connections} == set(sent['counts'])
        for conn in reader.connections:
            assert 500 < conn.msgcount < sent['counts'][conn.topic]
            stamps = [store.deserialize_cdr(raw, conn.msgtype).header.stamp
                      for _, _, raw in reader.messages(connections=[conn])]
            ns_ = [s.sec * 10**9 + s.nanosec for s in stamps]
            # everything received in the recording window is there: no hole in the sequence
            assert all(b - a == 1_000_000 for a, b in zip(ns_, ns_[1:]))
    assert 'closed' in (tmp_path / 'rec.log').read_text()


@pytest.mark.parametrize('extra, delay, seed',
                         [((), 1, 0), (('--delay', '2', '--seed', '4'), 2, 4)],
                         ids=['defaults', 'delay-2-seed-4'])
def test_eha_run_records_and_reports_a_lockstep_run_matching_offline(tmp_path: Path, extra,
                                                                     delay, seed):
    """``eha run`` starts the recorder too; its report of the bag equals ``eha sim``, with
    the run's overrides (stored in the bag) applied."""
    import json
    import subprocess
    import sys

    from eha_control.analysis.offline import simulate
    from eha_control.params import config_path, load_params

    env = ros_env(free_domain())
    bag = tmp_path / 'bag'
    p = subprocess.run(
        [sys.executable, '-m', 'eha_control.cli.main', 'run', '--mode', 'lockstep', '--duration',
         '0.5', '--bag', str(bag), '--json', '--log-dir', str(tmp_path / 'logs'), *extra],
        env=env, capture_output=True, text=True,
        timeout=150, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout)
    assert result['bag'] == str(bag)
    assert f'recording to {bag}' in p.stderr and 'figure' in p.stderr
    m = json.loads(Path(result['report_json']).read_text())
    assert Path(result['report_png']).is_file()
    assert m['bag_intact'] and m['mode'].startswith('lockstep')
    info = {k: result.get(k) for k in ('lost_commands', 'missed_samples', 'status')}
    assert m['gaps']['missing_samples'] == 0, (m['gaps'], m['message_counts'], info)
    assert m['gaps']['samples_without_command'] == 0, (m['gaps'], m['message_counts'], info)
    assert m['gaps']['duplicate_samples'] == 0, (m['gaps'], m['message_counts'], info)
    values = load_params(config_path('eha.yaml'))
    values['eha_sim']['seed'] = seed
    values['eha_controller']['delay_comp'] = delay
    offline = simulate(values, 0.5, delay=delay).metrics
    if extra:
        assert 'eha_sim.command_delay=2' in m['params_source'], m['params_source']
    assert m['samples'] == offline['samples']
    assert m['rms_e1_m'] == pytest.approx(offline['rms_e1_m'], rel=1e-6)
    assert m['peak_abs_u_A'] == pytest.approx(offline['peak_abs_u_A'], rel=1e-6)
    # every per-sample topic complete, to the end of the run (the recorder is stopped first
    # and drains until it holds expect_samples of each)
    for topic in ('/joint_states', '/sim/ground_truth', '/controller_state', '/valve_command'):
        assert m['message_counts'][topic] >= offline['samples'], (topic, m['message_counts'])
    log = (tmp_path / 'logs' / 'eha_recorder.log').read_text()
    assert 'subscribed to sim/ground_truth (all 5 loop topics matched' in log, log[-2000:]


def test_ground_truth_subscription_waits_for_the_loop_topics_then_times_out(tmp_path: Path):
    """Alone (no loop publishers) the recorder holds its sim/ground_truth subscription back
    until ``match_timeout_s`` and says which topics had no publisher; it then records."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                          '-p', f'output_dir:={tmp_path / "bag"}', '-p', 'match_timeout_s:=0.5',
                          '-p', 'stop_after_s:=1.5'], env=ros_env(free_domain()),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    line = next(ln for ln in out.splitlines() if 'subscribed to sim/ground_truth' in ln)
    assert 'after 0.5 s without a publisher on joint_states, valve_command' in line, line
    assert (tmp_path / 'bag' / 'metadata.yaml').is_file()


@pytest.mark.parametrize('param, text', [
    ('chunk_bytes:=5', 'chunk_bytes'),
    ('topics:=[nope]', "unknown topic(s) ['nope']"),
])
def test_bad_parameter_is_a_fatal_start_up_error(tmp_path: Path, param: str, text: str):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                        '-p', f'output_dir:={tmp_path / "bag"}', '-p', param],
                       env=ros_env(free_domain()), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    assert text in p.stderr
    assert not (tmp_path / 'bag').exists()


def test_existing_output_dir_is_refused(tmp_path: Path):
    import subprocess
    import sys

    (tmp_path / 'bag').mkdir()
    p = subprocess.run([sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
                        '-p', f'output_dir:={tmp_path / "bag"}'],
                       env=ros_env(free_domain()), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and 'eha_recorder.output_dir' in p.stderr
