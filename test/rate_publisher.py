"""Test helper process: publish the contract's series topics as the plant and the controller
do, and report what was sent.

    python test/rate_publisher.py --rate 1000 --batch 5 --duration 2.0 \\
        --topics joint_state_series,applied_current,controller_state,sim/ground_truth

Waits until every topic has ``--subscribers`` subscribers (the recorder), then publishes one
message per topic per ``batch`` samples for ``--duration`` seconds of samples, written with
the contract's CDR writers (``eha_msgs_py.cdr``): the series topics carry ``batch`` samples
(the last message fewer if the count is not a multiple), ``valve_command`` a horizon
answering each message's newest sample, ``joint_states`` the newest sample of every 20th
message.  Sample k is stamped ``first_stamp_ns + k / rate`` and its message goes out when its
newest sample is due (catching up after a stall).  ``--drop A:B`` leaves out the messages of
samples A..B-1 on the series topics (a gap made on purpose); ``--as-plant`` publishes the
plant's ``/diagnostics`` (``samples_published``, ``done`` at the end), so a report knows how
many samples there were.  At the end it prints ``{"published": true}``, waits for every
reader to acknowledge (at most ``--linger`` s), prints one JSON line ``{"counts": {topic:
messages}, "samples": {topic: n}, "first_stamp_ns": ..., ...}`` and exits 0.  SIGINT/SIGTERM
stop publishing early and still print the counts.  ``max_late_s``: the latest a message went
out after its newest sample was due (a publisher held up by a reader would show here).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from typing import Any

import rclpy
from rclpy.signals import SignalHandlerOptions

from eha_control.ros.runtime import diagnostic_array
from eha_msgs_py import cdr
from eha_msgs_py import contract as c

SERIES = ('joint_state_series', 'applied_current', 'controller_state', 'sim/ground_truth')


def _args(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    ap = argparse.ArgumentParser()
    ap.add_argument('--rate', type=float, default=1000.0, help='samples per second')
    ap.add_argument('--batch', type=int, default=1, help='samples per message (M)')
    ap.add_argument('--duration', type=float, default=2.0, help='seconds of samples')
    ap.add_argument('--topics', default=','.join(SERIES))
    ap.add_argument('--wait', type=float, default=20.0, help='max wait for subscribers [s]')
    ap.add_argument('--linger', type=float, default=3.0, help='max wait for acks at the end')
    ap.add_argument('--forever', action='store_true', help='publish until signalled')
    ap.add_argument('--subscribers', type=int, default=1)
    ap.add_argument('--drop', action='append', default=[], metavar='A:B',
                    help='leave out the series messages holding samples A..B-1')
    ap.add_argument('--as-plant', action='store_true', help="publish the plant's /diagnostics")
    ap.add_argument('--writer-depth', type=int, default=0,
                    help='writer history [messages] (0: the contract writer_qos)')
    from rclpy.utilities import remove_ros_args

    full = sys.argv if argv is None else ['rate_publisher', *argv]
    return ap.parse_args(remove_ros_args(full)[1:]), full


def _writers() -> dict[str, Any]:
    return {'joint_state_series': cdr.StateSeriesWriter('eha_joint'),
            'applied_current': cdr.SignalSeriesWriter(c.APPLIED_SIGNALS),
            'controller_state': cdr.SignalSeriesWriter(c.CONTROLLER_SIGNALS),
            'sim/ground_truth': cdr.SignalSeriesWriter(c.GROUND_TRUTH_SIGNALS),
            'horizon': cdr.HorizonWriter('eha_joint', 'test'),
            'joint_states': cdr.StateWriter('eha_joint')}


def _values(name: str, ks: range) -> list[float]:
    out: list[float] = []
    for k in ks:
        x = 0.01 * (k % 1000) / 1000.0
        out += {'joint_state_series': (x, 0.0, 1.0), 'applied_current': (0.01, 0.0),
                'controller_state': (0.0, x, 98.0, 1.0, 0.0, 0.01),
                'sim/ground_truth': (x, 0.0, 0.0, 98.0, 1.0)}[name]
    return out


def _publish(t: Any, p: Any, writers: dict[str, Any], first: int, dt: int, ks: range,
             dropped: bool, msgs: int) -> int | None:
    """One message of topic ``t`` for samples ``ks``: the samples it carried, or None when
    none went out (a dropped series message, joint_states between its messages)."""
    newest = first + ks[-1] * dt
    if t.name in SERIES:
        if dropped:
            return None
        p.publish(writers[t.name].pack(first + ks[0] * dt, _values(t.name, ks),
                                       [i * dt for i in range(len(ks))]))
        return len(ks)
    if t is c.VALVE_COMMAND:  # a horizon of 2 M currents after the newest sample
        h = 2 * len(ks)
        p.publish(writers['horizon'].pack(newest, [0.01] * h, [(i + 1) * dt for i in range(h)]))
        return 0
    if t is c.JOINT_STATES and msgs % 20 == 0:
        p.publish(writers['joint_states'].pack(newest, 0.0, 0.0, 1.0))
        return 0
    return None


def _diag(node: Any, pub: Any, n: int, done: bool) -> None:
    pub.publish(diagnostic_array(node, 'done' if done else 'running',
                                 {'samples_published': n, 'last_sample': n - 1, 'done': done}))


def main(argv: list[str] | None = None) -> int:
    args, full = _args(argv)
    known = {t.name: t for t in c.TOPICS}
    topics = [known[n] for n in args.topics.split(',') if n]
    drops = [tuple(int(v) for v in d.split(':')) for d in args.drop]
    stop: list[int] = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.append(signum))
    rclpy.init(args=full, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('eha_sim' if args.as_plant else 'rate_publisher')
    pubs = []
    for t in topics:
        qos = t.writer_qos()
        if args.writer_depth:
            qos.depth = args.writer_depth
        pubs.append((t, node.create_publisher(t.type, t.name, qos)))
    diag = node.create_publisher(c.DIAGNOSTICS.type, c.DIAGNOSTICS.name, c.DIAGNOSTICS.qos())
    names = {t.name: node.resolve_topic_name(t.name) for t in topics}
    counts = dict.fromkeys(names.values(), 0)
    samples = dict.fromkeys(names.values(), 0)
    deadline = time.monotonic() + args.wait
    while not stop and any(p.get_subscription_count() < args.subscribers for _, p in pubs):
        if time.monotonic() > deadline:
            print(json.dumps({'error': 'no subscriber', 'counts': counts}), flush=True)
            return 1
        time.sleep(0.02)
    if args.as_plant:
        _diag(node, diag, 0, False)
    time.sleep(0.3)  # let the matched subscriptions settle
    writers = _writers()
    m, dt = args.batch, int(round(1e9 / args.rate))
    n_total = None if args.forever else int(round(args.duration * args.rate))
    first, t0 = time.time_ns(), time.monotonic_ns()
    print(json.dumps({'started': True, 'first_stamp_ns': first}), flush=True)
    k0, msgs, last_diag, late_ns = 0, 0, time.monotonic(), 0
    while not stop and (n_total is None or k0 < n_total):
        ks = range(k0, k0 + m if n_total is None else min(k0 + m, n_total))
        due = t0 + ks[-1] * dt
        now = time.monotonic_ns()
        if now < due:
            time.sleep((due - now) / 1e9)
            continue
        late_ns = max(late_ns, now - due)
        dropped = any(a <= k < b for a, b in drops for k in ks)
        for t, p in pubs:
            n = _publish(t, p, writers, first, dt, ks, dropped, msgs)
            if n is not None:
                counts[names[t.name]] += 1
                samples[names[t.name]] += n
        k0, msgs = ks[-1] + 1, msgs + 1
        if args.as_plant and time.monotonic() - last_diag >= 1.0:
            _diag(node, diag, k0, False)
            last_diag = time.monotonic()
    if args.as_plant:
        _diag(node, diag, k0, True)
    end_ns = time.monotonic_ns()
    print(json.dumps({'published': True}), flush=True)  # (before waiting for the acks)
    from rclpy.duration import Duration

    acked = all(p.wait_for_all_acked(Duration(seconds=args.linger)) for _, p in pubs)
    print(json.dumps({'counts': counts, 'samples': samples, 'samples_published': k0,
                      'first_stamp_ns': first, 'rate_hz': args.rate, 'batch': m,
                      'acked': acked, 'published_s': (end_ns - t0) / 1e9,
                      'max_late_s': late_ns / 1e9}),
          flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
