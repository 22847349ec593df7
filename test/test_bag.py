"""eha bag: chunked writing, lenient scanning, repair (synthetic bags, a SIGKILL'd recorder)."""

from __future__ import annotations

import functools
import signal
import time
from pathlib import Path

import pytest

pytest.importorskip('rosbags')

from eha_control import bag as eb  # noqa: E402
from eha_control.cli.bag import main as bag_main  # noqa: E402

JS = 'sensor_msgs/msg/JointState'


@functools.cache
def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _cdr(k: int) -> bytes:
    store = _store()
    T = store.types
    import numpy as np

    msg = T[JS](
        header=T['std_msgs/msg/Header'](
            stamp=T['builtin_interfaces/msg/Time'](sec=k // 1000, nanosec=(k % 1000) * 10**6),
            frame_id=''),
        name=['eha_joint'], position=np.array([k * 1e-6]), velocity=np.array([0.0]),
        effort=np.array([1.0]))
    return bytes(store.serialize_cdr(msg, JS))


def _write(path: Path, n: int, chunk_bytes: int = 2048) -> None:
    with eb.BagWriter(path, chunk_bytes=chunk_bytes, custom_data={'k': 'v'}) as w:
        c1 = w.add_topic('/joint_states', JS, [eb.contract_qos(True, 10, False)])
        c2 = w.add_topic('/valve_command', JS, [eb.contract_qos(True, 10, False)])
        for k in range(n):
            w.write(c1, 10**9 + k * 10**6, _cdr(k))
            w.write(c2, 10**9 + k * 10**6 + 10**5, _cdr(k))


def test_writer_makes_small_chunks_and_a_complete_bag(tmp_path: Path):
    _write(tmp_path / 'b', 500)
    info = eb.bag_info(tmp_path / 'b')
    assert info.intact and info.messages == 1000
    assert info.topics['/joint_states'] == {'type': JS, 'count': 500}
    scan = eb.scan_mcap(tmp_path / 'b' / 'b.mcap')
    assert scan.complete and scan.error is None and scan.messages == 1000
    assert scan.chunks > 20  # 2 KiB chunks, not rosbags' 1 MiB


def test_flush_closes_the_pending_chunk(tmp_path: Path):
    w = eb.BagWriter(tmp_path / 'b', chunk_bytes=1 << 20)
    c = w.add_topic('/joint_states', JS)
    w.write(c, 1, _cdr(0))
    assert w.flush() is True
    assert w.flush() is False  # nothing pending
    # the flushed chunk is on disk before close: a scan of the open file sees the message
    assert eb.scan_mcap(w.mcap_path).messages == 1
    w.close()


@pytest.mark.parametrize('keep', [0.9, 0.5, 0.1])
def test_repair_of_a_truncated_bag_keeps_every_complete_chunk(tmp_path: Path, keep: float):
    from rosbags.highlevel import AnyReader

    _write(tmp_path / 'good', 1000)
    data = (tmp_path / 'good' / 'good.mcap').read_bytes()
    broken = tmp_path / 'run'
    broken.mkdir()
    cut = int(len(data) * keep)
    (broken / 'run.mcap').write_bytes(data[:cut])  # like SIGKILL: no summary, no metadata.yaml
    with pytest.raises(Exception):  # noqa: B017 - whatever rosbags raises
        with AnyReader([broken]):
            pass
    it, how = eb.open_messages(broken)  # the lenient path used by the report
    n_scan = sum(1 for _ in it)
    assert how['intact'] is False and 'not closed' in how['warning']
    res = eb.repair(broken)
    assert res['repaired'] and res['messages'] == n_scan
    assert res['bytes_dropped'] < 2 * 2048 + 512  # at most the chunk being written
    with AnyReader([broken]) as reader:
        assert sum(c.msgcount for c in reader.connections) == n_scan
        ts = [t for _, t, _ in reader.messages()]
    assert ts == sorted(ts)
    # the messages kept are exactly a prefix of what was written
    per_topic = res['topics']
    assert abs(per_topic['/joint_states'] - per_topic.get('/valve_command', 0)) <= 40
    assert eb.repair(broken)['repaired'] is False  # idempotent


def test_repair_cli_and_info_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    _write(tmp_path / 'good', 200)
    data = (tmp_path / 'good' / 'good.mcap').read_bytes()
    d = tmp_path / 'x'
    d.mkdir()
    (d / 'x.mcap').write_bytes(data[: len(data) * 2 // 3])
    assert bag_main(['info', str(d)]) == 0
    assert 'NOT intact' in capsys.readouterr().out
    assert bag_main(['repair', str(d), '--keep-original']) == 0
    out = capsys.readouterr().out
    assert 'repaired' in out and (d / 'x.mcap.orig').is_file()
    assert bag_main(['info', str(d)]) == 0
    assert 'intact;' in capsys.readouterr().out


def test_garbage_is_an_error_not_a_crash(tmp_path: Path):
    d = tmp_path / 'g'
    d.mkdir()
    (d / 'g.mcap').write_bytes(b'not an mcap file at all')
    assert bag_main(['repair', str(d)]) == 2
    assert bag_main(['repair', str(tmp_path / 'missing')]) == 2
    empty = tmp_path / 'e'
    empty.mkdir()
    (empty / 'e.mcap').write_bytes(b'')
    it, how = eb.open_messages(empty)
    assert list(it) == [] and how['intact'] is False


# --------------------------------------------------------------- the recorder's ledger
def test_ledger_counts_samples_gaps_and_duplicates():
    from eha_control.bag.ledger import SampleLedger

    led = SampleLedger(1_000_000)
    t = led.topic('joint_state_series')
    assert led.add(t, 0, 5, 0) == 0
    assert led.add(t, 5_000_000, 5, 0) == 0
    assert led.add(t, 20_000_000, 5, 0) == 10  # samples 10..19 never came
    assert led.add(t, 0, 5, 0) == 0  # a re-published first message (lockstep handshake)
    assert led.add(t, 22_000_000, 5, 0) == 0  # overlaps 22..24, adds 25, 26
    assert (t.samples, t.missing, t.gaps, t.largest_gap, t.duplicates) == (17, 10, 1, 10, 8)
    assert t.next_ns == 27_000_000 and t.messages == 5
    assert led.complete(17) and not led.complete(18)
    assert led.missing_by_topic() == {'joint_state_series': 10}
    assert led.lag.n == 0  # simulated-time stamps: no lag
    with pytest.raises(ValueError, match='sample period must be > 0 ns'):
        SampleLedger(0)


def test_ledger_lag_is_receive_time_minus_the_newest_samples_stamp():
    from eha_control.bag.ledger import LAG_BIN_NS, SampleLedger

    led = SampleLedger(1_000_000)
    t = led.topic('applied_current')
    base = 1_700_000_000 * 10**9
    for i in range(100):  # 5 samples per message, received 2 ms after the newest
        led.add(t, base + 5_000_000 * i, 5, base + 5_000_000 * i + 4_000_000 + 2_000_000)
    led.add(t, base + 500_000_000, 5, base + 504_000_000 + 900_000_000)  # 0.9 s late
    s = led.lag.summary()
    assert s['n'] == 101 and s['max'] == pytest.approx(0.9)
    assert 2e-3 <= s['p50'] <= 2e-3 + LAG_BIN_NS * 1e-9 + 1e-12
    assert s['p99'] <= 2e-3 + LAG_BIN_NS * 1e-9 + 1e-12
    assert led.lag.percentile(1.0) == pytest.approx(0.9)
    assert t.last_lag_ns == 900_000_000


def test_diagnostics_cdr_reader_reads_what_rclpy_writes():
    pytest.importorskip('rclpy')
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.serialization import serialize_message

    from eha_msgs_py.cdr import read_diagnostics_cdr
    from eha_msgs_py.errors import ContractError

    a = DiagnosticArray(status=[
        DiagnosticStatus(level=b'\x02', name='eha_sim: loop', message='done',
                         hardware_id='eha_sim', values=[KeyValue(key='samples_published',
                                                                 value='501'),
                                                        KeyValue(key='done', value='True')]),
        DiagnosticStatus(level=b'\x01', name='x', message='ü', hardware_id='', values=[])])
    a.header.stamp.sec, a.header.stamp.nanosec, a.header.frame_id = 5, 7, 'base'
    data = serialize_message(a)
    assert read_diagnostics_cdr(data) == (5_000_000_007, [
        (2, 'eha_sim: loop', 'done', 'eha_sim', {'samples_published': '501', 'done': 'True'}),
        (1, 'x', 'ü', '', {})])
    with pytest.raises(ContractError, match='DiagnosticArray: malformed CDR'):
        read_diagnostics_cdr(data[:30])


def test_eha_run_gives_the_recorder_a_priority_below_the_loops():
    from eha_control.cli.recording import recorder_args
    from eha_control.params.node_local import RECORDER_PRIORITY_BELOW, recorder_priority

    assert recorder_priority(0) == 0 and recorder_priority(50) == 50 - RECORDER_PRIORITY_BELOW
    assert recorder_priority(3) == 1  # still real-time, still below the loop
    args = recorder_args(Path('bag'), None, loop_priority=50)
    assert f'eha_recorder:realtime_priority:={50 - RECORDER_PRIORITY_BELOW}' in args
    assert not any('realtime_priority' in a for a in recorder_args(Path('bag'), None))
    from eha_control.cli.bringup import process_specs  # what eha run starts

    for loop, want in ((50, 40), (0, None)):
        specs = process_specs({}, lockstep=False, duration=1.0, summary_file=Path('s.json'),
                              record=Path('bag'), realtime_priority=loop)
        rec = next(s for s in specs if s.name == 'eha_recorder')
        got = [a for a in rec.ros_args if 'realtime_priority' in a]
        assert got == ([f'eha_recorder:realtime_priority:={want}'] if want else []), got


def test_recorder_parameters_are_in_the_registry():
    """issue 11: the recorder declares its parameters from params.node_local, like every
    other node (no descriptors of its own)."""
    import ast

    from eha_control.params.node_local import NODE_LOCAL, RECORDER_EXTRAS

    assert set(NODE_LOCAL['eha_recorder']) == {e.name for e in RECORDER_EXTRAS} >= {
        'output_dir', 'chunk_bytes', 'flush_period_s', 'queue_depth', 'topics', 'params_file',
        'overrides', 'match_timeout_s', 'expect_samples', 'stop_after_s', 'lag_warn_s',
        'realtime_priority'}
    src = (Path(__file__).resolve().parent.parent / 'eha_control' / 'ros' /
           'recorder_node.py').read_text()
    tree = ast.parse(src)
    calls = {n.func.attr for n in ast.walk(tree) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Attribute)}
    assert 'declare_parameter' not in calls and 'ParameterDescriptor' not in src
    for fn in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)):
        assert fn.end_lineno - fn.lineno + 1 <= 80, fn.name


def test_params_files_check_the_recorders_section_against_the_registry(tmp_path: Path):
    from eha_control.params import ParamError, load_params

    f = tmp_path / 'p.yaml'
    f.write_text('eha_recorder:\n  ros__parameters:\n    chunk_bytes: 4096\n'
                 '    topics: [joint_state_series]\n    use_sim_time: false\n')
    assert load_params(f) == load_params(None)  # valid, and nothing of the shared schema
    for body, text in [('chunk_byte: 4096', 'unknown parameter eha_recorder.chunk_byte (did '
                        'you mean chunk_bytes?)'),
                       ('chunk_bytes: 10', 'eha_recorder.chunk_bytes = 10 is out of range'),
                       ('topics: [a, 1]', 'expected a list of strings'),
                       ('lag_warn_s: 1', 'has the wrong type: expected float')]:
        f.write_text(f'eha_recorder:\n  ros__parameters:\n    {body}\n')
        with pytest.raises(ParamError) as err:
            load_params(f)
        assert text in str(err.value), str(err.value)


@pytest.mark.ros
@pytest.mark.realtime
@pytest.mark.slow
def test_recorder_killed_with_sigkill_is_recovered_by_repair(tmp_path: Path):
    """SIGKILL mid-run: ``repair`` keeps every complete chunk and what is lost is the tail
    (at most a flush period and the chunk being filled).  The report of the repaired bag
    finds no hole before the tail, takes the recorder's own counts from its last
    /diagnostics, and cannot call the bag complete: the plant's final count is not in it."""
    pytest.importorskip('rclpy')
    from recording_helpers import (
        Procs,
        bag_samples,
        free_domain,
        namespace,
        read_json_line,
        ros_env,
        start_publisher,
        start_recorder,
    )
    from rosbags.highlevel import AnyReader

    from eha_control.bag.run_data import load_run

    procs = Procs()
    chunk = 16384
    try:
        env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
        rec = start_recorder(procs, env, ns, bag, tmp_path / 'rec.log',
                             f'chunk_bytes:={chunk}', 'flush_period_s:=0.1',
                             'match_timeout_s:=0.5', 'overrides:=eha_sim.samples_per_message=5')
        pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--batch', '5',
                              '--forever', '--as-plant', '--topics',
                              'joint_state_series,applied_current,valve_command,'
                              'controller_state')
        read_json_line(pub, 40.0)
        time.sleep(2.0)
        killed_at = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        assert rec.wait(timeout=10.0) == -signal.SIGKILL
        pub.send_signal(signal.SIGINT)
        sent = read_json_line(pub, 15.0)
    finally:
        procs.close()
    assert not (bag / 'metadata.yaml').exists()
    res = eb.repair(bag)
    assert res['repaired']
    assert res['bytes_dropped'] <= chunk + 4096
    with AnyReader([bag]) as reader:
        assert {c.topic for c in reader.connections} - {'/diagnostics'} == set(sent['counts'])
        last = max(t for _, t, _ in reader.messages())
        for conn in reader.connections:
            if conn.topic != '/diagnostics':
                assert 100 < conn.msgcount < sent['counts'][conn.topic]
    # what is lost is the tail: the bag reaches to within a flush period (+ VM stalls) of
    # the kill, and no message before that is missing
    assert killed_at - last < 1.0e9
    for topic, (n, stamps) in bag_samples(bag).items():
        assert all(b - a == 5_000_000 for a, b in zip(stamps, stamps[1:])), topic
    run = load_run(bag)
    f = run.facts
    assert f['missing_by_topic'] == {'joint_state_series': 0, 'applied_current': 0,
                                     'controller_state': 0}
    assert f['samples_expected'] is None and 'lower bound' in f['samples_expected_source']
    assert f['bag_complete'] is None  # nothing missing that the bag knows of; not provable
    assert f['recorder'] is not None and 'did not close the bag' in f['recorder']['from']
