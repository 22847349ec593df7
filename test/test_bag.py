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


@pytest.mark.ros
@pytest.mark.realtime
def test_recorder_killed_with_sigkill_is_recovered_by_repair(tmp_path: Path):
    pytest.importorskip('rclpy')
    from recording_helpers import (
        Procs,
        free_domain,
        namespace,
        read_json_line,
        ros_env,
        start_publisher,
        start_recorder,
    )
    from rosbags.highlevel import AnyReader

    procs = Procs()
    chunk = 16384
    try:
        env, ns, bag = ros_env(free_domain()), namespace(), tmp_path / 'bag'
        rec = start_recorder(procs, env, ns, bag, tmp_path / 'rec.log',
                             f'chunk_bytes:={chunk}', 'flush_period_s:=0.1')
        pub = start_publisher(procs, env, ns, tmp_path / 'pub.log', '--rate', '1000',
                              '--forever', '--topics', 'joint_states,valve_command,'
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
        assert {c.topic for c in reader.connections} == set(sent['counts'])
        last = max(t for _, t, _ in reader.messages())
        for conn in reader.connections:
            assert 1000 < conn.msgcount < sent['counts'][conn.topic]
    # what is lost is the tail: the bag reaches to within a flush period (+ VM stalls) of
    # the kill
    assert killed_at - last < 1.0e9
