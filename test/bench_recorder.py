"""Benchmark (not a test): eha_recorder CPU at N x 1 kHz topics, and what SIGKILL loses.

    PYTHONPATH=. .venv/bin/python test/bench_recorder.py [--seconds 10] [--topics 3]

Starts the recorder and ``rate_publisher.py`` as real processes on a private domain and
namespace, reads the recorder's utime + stime from /proc over the publishing window, checks
the counts, then repeats with a SIGKILL mid-run and reports the messages and bytes lost
after ``eha bag repair``.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from recording_helpers import (  # noqa: E402
    Procs,
    bag_counts,
    cpu_seconds,
    namespace,
    read_json_line,
    ros_env,
    start_publisher,
    start_recorder,
)

ALL = ['joint_states', 'valve_command', 'controller_state', 'applied_current',
       'sim/ground_truth']


def cpu_run(tmp: Path, seconds: float, topics: list[str], domain: int) -> dict[str, object]:
    procs = Procs()
    try:
        env, ns, bag = ros_env(domain), namespace(), tmp / 'cpu_bag'
        rec = start_recorder(procs, env, ns, bag, tmp / 'rec.log')
        pub = start_publisher(procs, env, ns, tmp / 'pub.log', '--rate', '1000',
                              '--duration', str(seconds), '--topics', ','.join(topics))
        read_json_line(pub, 60.0)
        c0, w0 = cpu_seconds(rec.pid), time.monotonic()
        p0 = cpu_seconds(pub.pid)
        sent = read_json_line(pub, seconds + 60.0)
        c1, w1 = cpu_seconds(rec.pid), time.monotonic()
        p1 = cpu_seconds(pub.pid)
        pub.wait(timeout=10)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=20)
    finally:
        procs.close()
    got = bag_counts(bag)
    lost = {t: n - got.get(t, 0) for t, n in sent['counts'].items()}
    return {
        'topics': len(topics),
        'rate_hz_per_topic': 1000.0,
        'window_s': round(w1 - w0, 3),
        'recorder_cpu_percent_of_one_core': round(100.0 * (c1 - c0) / (w1 - w0), 1),
        'publisher_cpu_percent_of_one_core': round(100.0 * (p1 - p0) / (w1 - w0), 1),
        'sent': sent['counts'],
        'lost': lost,
        'bag_bytes': (bag / 'cpu_bag.mcap').stat().st_size,
    }


def kill_run(tmp: Path, seconds: float, topics: list[str], domain: int,
             chunk: int, flush: float) -> dict[str, object]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from eha_control.bag import repair

    procs = Procs()
    bag = tmp / f'kill_{chunk}'
    try:
        env, ns = ros_env(domain), namespace()
        rec = start_recorder(procs, env, ns, bag, tmp / 'rec_kill.log',
                             f'chunk_bytes:={chunk}', f'flush_period_s:={flush}')
        pub = start_publisher(procs, env, ns, tmp / 'pub_kill.log', '--rate', '1000',
                              '--forever', '--topics', ','.join(topics))
        read_json_line(pub, 60.0)
        time.sleep(seconds)
        killed_at = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
        pub.send_signal(signal.SIGINT)
        read_json_line(pub, 20.0)
    finally:
        procs.close()
    res = repair(bag)
    store = get_typestore(Stores.ROS2_JAZZY)
    lost_msgs = {}
    with AnyReader([bag]) as reader:
        for conn in reader.connections:
            last = 0
            for _, _, raw in reader.messages(connections=[conn]):
                s = store.deserialize_cdr(raw, conn.msgtype).header.stamp
                last = max(last, s.sec * 10**9 + s.nanosec)
            # samples stamped between the last one kept and the kill were published (1 kHz)
            lost_msgs[conn.topic] = max(0, (killed_at - last) // 1_000_000)
    return {
        'chunk_bytes': chunk,
        'flush_period_s': flush,
        'bytes_dropped_from_file': res['bytes_dropped'],
        'messages_recovered': res['messages'],
        'messages_lost_per_topic_at_kill': lost_msgs,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--topics', type=int, default=3)
    ap.add_argument('--domain', type=int, default=None, help='default: a free one of 30-49')
    args = ap.parse_args()
    topics = ALL[: args.topics]
    if args.domain is None:
        from recording_helpers import free_domain

        args.domain = free_domain()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {'cpu': cpu_run(tmp, args.seconds, topics, args.domain),
               'sigkill': [kill_run(tmp, 3.0, topics, args.domain, 65536, 0.2),
                           kill_run(tmp, 3.0, topics, args.domain, 16384, 0.1)]}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
