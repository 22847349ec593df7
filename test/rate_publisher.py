"""Test helper process: publish contract messages at a fixed rate and report what was sent.

    python test/rate_publisher.py --rate 1000 --duration 2.0 --topics joint_states,valve_command

Waits until every topic has a subscriber (the recorder; ``--subscribers N``: N of them), publishes one message per topic per
period for ``--duration`` seconds (catching up after a stall, so the count is
``rate * duration`` unless stopped), waits ``--linger`` seconds for reliable delivery, then
prints one JSON line ``{"counts": {topic: n}, "first_stamp_ns": ..., "rate_hz": ...}`` and
exits 0.  SIGINT/SIGTERM stop publishing early and still print the counts.  Message stamps
are ``first_stamp_ns + k / rate``: consecutive samples, so a reader can find gaps.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import rclpy
from rclpy.signals import SignalHandlerOptions

from eha_msgs_py import contract as c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--duration', type=float, default=2.0)
    ap.add_argument('--topics', default='joint_states,valve_command,controller_state')
    ap.add_argument('--wait', type=float, default=20.0, help='max wait for subscribers [s]')
    ap.add_argument('--linger', type=float, default=0.5)
    ap.add_argument('--forever', action='store_true', help='publish until signalled')
    ap.add_argument('--subscribers', type=int, default=1,
                    help='wait until every topic has this many subscribers')
    from rclpy.utilities import remove_ros_args

    full = sys.argv if argv is None else ['rate_publisher', *argv]
    args = ap.parse_args(remove_ros_args(full)[1:])
    known = {t.name: t for t in c.TOPICS}
    topics = [known[n] for n in args.topics.split(',') if n]
    stop: list[int] = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.append(signum))
    rclpy.init(args=full, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('rate_publisher')
    pubs = [(t, node.create_publisher(t.type, t.name, t.qos())) for t in topics]
    counts = {node.resolve_topic_name(t.name): 0 for t in topics}
    names = [node.resolve_topic_name(t.name) for t in topics]
    deadline = time.monotonic() + args.wait
    while not stop and any(p.get_subscription_count() < args.subscribers for _, p in pubs):
        if time.monotonic() > deadline:
            print(json.dumps({'error': 'no subscriber', 'counts': counts}), flush=True)
            return 1
        time.sleep(0.02)
    time.sleep(0.2)  # let the matched subscriptions settle
    period_ns = int(round(1e9 / args.rate))
    first = time.time_ns()
    t0 = time.monotonic_ns()
    k = 0
    n_total = None if args.forever else int(round(args.duration * args.rate))
    print(json.dumps({'started': True}), flush=True)
    while not stop and (n_total is None or k < n_total):
        due = t0 + k * period_ns
        now = time.monotonic_ns()
        if now < due:
            time.sleep((due - now) / 1e9)
            continue
        stamp = first + k * period_ns
        x = 0.01 * (k % 1000) / 1000.0
        for (t, p), name in zip(pubs, names):
            if t is c.CONTROLLER_STATE:
                msg = c.make_signals(stamp, c.CONTROLLER_SIGNALS, [0.0, x, 98.0, 1.0, 0.0, 0.01])
            elif t is c.GROUND_TRUTH:
                msg = c.make_signals(stamp, c.GROUND_TRUTH_SIGNALS, [x, 0.0, 0.0, 98.0, 1.0])
            elif t in (c.VALVE_COMMAND, c.APPLIED_CURRENT):
                msg = c.make_command(stamp, 'eha_joint', 0.01)
            else:
                msg = c.make_state(stamp, 'eha_joint', x, 0.0, 1.0)
            p.publish(msg)
            counts[name] += 1
        k += 1
    end = time.monotonic() + args.linger
    while time.monotonic() < end and not (stop and len(stop) > 1):
        time.sleep(0.02)
    print(json.dumps({'counts': counts, 'first_stamp_ns': first, 'rate_hz': args.rate,
                      'published_s': (time.monotonic_ns() - t0) / 1e9}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
