"""``eha_recorder`` — records every contract topic to a rosbag2 bag folder in MCAP storage.

Raw (serialized) subscriptions on every topic of ``eha_msgs_py.contract.TOPICS`` (which
includes ``/diagnostics`` and ``/clock``) with the contract's QoS, written as received into
an MCAP file through rosbags (ros2msg schemas embedded, so Foxglove and ``ros2 bag`` can
open it).  A topic appears in the bag from its first message.  The log time of a message
is its receive time on the recorder's clock (system time unless ``use_sim_time``).

Crash safety: SIGINT / SIGTERM close the bag (summary + ``metadata.yaml``) once the messages
already on their way are in (recording goes on until 0.2 s without a message, at most 1 s;
a second signal closes at once).  After SIGKILL
``eha bag repair DIR`` rebuilds it; at most the chunk being filled is lost — a chunk is
closed every ``chunk_bytes`` or every ``flush_period_s``, whichever comes first.

Parameters (all read-only: they apply at start-up):

* ``output_dir`` — bag folder to create (must not exist); '' = ``bags/eha_<UTC time>``.
* ``chunk_bytes`` — MCAP chunk size limit [bytes].
* ``flush_period_s`` — longest time a received message waits before reaching the file [s].
* ``queue_depth`` — subscription queue depth (>= the contract's, so a stall of the recorder
  of ``queue_depth`` samples loses nothing; reliability/durability are the contract's).
* ``topics`` — contract topic names to record; empty = all of them.
* ``params_file`` — the run's params YAML, stored in the bag's ``custom_data``
  (``eha.params_yaml``) so ``eha report`` knows the limits the run used.
* ``overrides`` — the run's ``NODE.PARAM=VALUE`` overrides, ``;``-separated, stored beside
  the params file (``eha.overrides``).
* ``expect_samples`` — on stop, keep draining (up to 4 s) until every per-sample topic holds
  this many distinct samples (``eha run`` sets it in lockstep, where every planned sample is
  published); 0: drain until 0.2 s without a message.
* ``stop_after_s`` — stop and close after this long (0 = until SIGINT/SIGTERM) [s].

Start-up: the sim publishes sample 0 only once it counts the recorder's ``sim/ground_truth``
subscription (``eha_sim.wait_for_subscribers``), but it cannot see the recorder's readers of
the controller's topics, and a lockstep run of 500 samples can be over before discovery has
matched them.  So the recorder subscribes to ``sim/ground_truth`` last: once every loop topic
(``LOOP_TOPICS``) it records has a publisher matched for ``_MATCH_SETTLE_S``, or after
``match_timeout_s`` (default 10 s: a plant without some of them), and says which.
``eha run`` sets ``defer_ground_truth: false``: there every writer of the loop waits for the
recorder's readers before its first message (``wait_for_readers``), so it subscribes to
everything at once.
"""

from __future__ import annotations

import signal
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from eha_control.bag import BagError, BagWriter, contract_qos
from eha_msgs_py import contract as C
from eha_msgs_py.contract import TOPICS, Topic

__all__ = ['LOOP_TOPICS', 'RecorderNode', 'default_bag_dir', 'main']

#: topics whose publishers the recorder waits for before subscribing to sim/ground_truth
LOOP_TOPICS = (C.JOINT_STATES.name, C.VALVE_COMMAND.name, C.APPLIED_CURRENT.name,
               C.CONTROLLER_STATE.name, C.REFERENCE.name)
#: longest wait on stop for expect_samples (covers one Fast DDS heartbeat period, 3 s)
EXPECT_DRAIN_S = 4.0
#: the per-sample topics ``expect_samples`` counts, and how many samples fewer each carries
EXPECT_TOPICS = {C.JOINT_STATES.name: 0, C.GROUND_TRUTH.name: 0, C.VALVE_COMMAND.name: 0,
                 C.CONTROLLER_STATE.name: 0, C.APPLIED_CURRENT.name: 1}
_MATCH_SETTLE_S = 0.5  #: as bringup.Monitor: time for the writers to discover our readers too
_MATCH_TIMEOUT_S = 10.0


def default_bag_dir(root: str | Path = 'bags') -> Path:
    """A fresh folder name ``<root>/eha_<UTC yyyymmdd_HHMMSS>`` (suffixed if it exists)."""
    stamp = datetime.now(timezone.utc).strftime('%Y%m%d_%H%M%S')
    base = Path(root) / f'eha_{stamp}'
    path, i = base, 1
    while path.exists():
        path = base.with_name(f'{base.name}_{i}')
        i += 1
    return path


class RecorderNode(Node):
    """Raw subscriptions -> ``BagWriter``; everything happens in the executor's thread."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('eha_recorder', **kwargs)
        ro = {'read_only': True}
        self.declare_parameter('output_dir', '', ParameterDescriptor(
            description="bag folder to create (must not exist); '' = bags/eha_<UTC time>",
            **ro))
        self.declare_parameter('chunk_bytes', 65536, ParameterDescriptor(
            description='MCAP chunk size limit [bytes]; bounds what SIGKILL can lose',
            integer_range=[IntegerRange(from_value=1024, to_value=16 * 1024 * 1024, step=1)],
            **ro))
        self.declare_parameter('flush_period_s', 0.2, ParameterDescriptor(
            description='a received message reaches the file within this time [s]',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=10.0)], **ro))
        self.declare_parameter('queue_depth', 1000, ParameterDescriptor(
            description='subscription queue depth (>= the contract depth of each topic)',
            integer_range=[IntegerRange(from_value=1, to_value=100000, step=1)], **ro))
        self.declare_parameter('topics', [''], ParameterDescriptor(
            description='contract topic names to record; empty = all', **ro))
        self.declare_parameter('params_file', '', ParameterDescriptor(
            description="the run's params YAML, stored in the bag's custom_data", **ro))
        self.declare_parameter('overrides', '', ParameterDescriptor(
            description="the run's NODE.PARAM=VALUE overrides on top of params_file, separated "
            "by ';' (eha run --set/--case/--seed/--delay), stored in the bag's custom_data",
            **ro))
        self.declare_parameter('match_timeout_s', _MATCH_TIMEOUT_S, ParameterDescriptor(
            description='subscribe to sim/ground_truth after this long even if a loop topic '
            'has no publisher yet [s] (see the module doc, start-up)',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=600.0)], **ro))
        self.declare_parameter('defer_ground_truth', True, ParameterDescriptor(
            description='subscribe to sim/ground_truth only once the loop topics have '
            'publishers (see the module doc, start-up); false: at once, for a bring-up whose '
            "writers wait for this recorder's readers (eha run: wait_for_readers)", **ro))
        self.declare_parameter('expect_samples', 0, ParameterDescriptor(
            description='on stop, keep draining (up to 4 s) until every per-sample topic '
            'holds this many distinct samples; 0 = unknown (drain until 0.2 s quiet)',
            integer_range=[IntegerRange(from_value=0, to_value=2**31 - 1, step=1)], **ro))
        self.declare_parameter('stop_after_s', 0.0, ParameterDescriptor(
            description='stop and close after this long; 0 = until SIGINT/SIGTERM [s]',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0e6)], **ro))

        p = {n: self.get_parameter(n).value for n in (
            'output_dir', 'chunk_bytes', 'flush_period_s', 'queue_depth', 'topics',
            'params_file', 'overrides', 'match_timeout_s', 'expect_samples', 'stop_after_s',
            'defer_ground_truth')}
        self.expect_samples = int(p['expect_samples'])
        #: distinct stamps (raw sec + nsec) per per-sample topic, for ``expect_samples``
        self._stamps: dict[str, set[bytes]] = {}
        self._match_timeout_s = float(p['match_timeout_s'])
        self.stop_after_s = float(p['stop_after_s'])
        wanted = [t for t in (p['topics'] or []) if t]
        known = {t.name: t for t in TOPICS}
        unknown = [t for t in wanted if t not in known]
        if unknown:
            msg = (f'parameter eha_recorder.topics: unknown topic(s) {unknown}; contract '
                   f'topics are {sorted(known)}')
            raise ValueError(msg)
        self.topics: list[Topic] = [known[n] for n in wanted] if wanted else list(TOPICS)
        out = Path(p['output_dir']) if p['output_dir'] else default_bag_dir()
        custom = {'eha.recorder': f"chunk_bytes={p['chunk_bytes']} "
                  f"flush_period_s={p['flush_period_s']} queue_depth={p['queue_depth']}",
                  'eha.node_namespace': self.get_namespace()}
        if p['params_file']:
            try:
                custom['eha.params_yaml'] = Path(p['params_file']).read_text()
                custom['eha.params_file'] = str(p['params_file'])
            except OSError as err:
                msg = f"parameter eha_recorder.params_file: cannot read {p['params_file']}: {err}"
                raise ValueError(msg) from None
        if p['overrides']:
            custom['eha.overrides'] = str(p['overrides'])
        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.bag = BagWriter(out, chunk_bytes=int(p['chunk_bytes']), custom_data=custom)
        except BagError as err:
            msg = f'parameter eha_recorder.output_dir = {str(out)!r}: {err}'
            raise BagError(msg) from None
        self.bag_path = out
        sim = bool(self.get_parameter('use_sim_time').value)
        clock = self.get_clock()
        self._now = (lambda: clock.now().nanoseconds) if sim else time.time_ns
        self._subs = []
        self._depth = int(p['queue_depth'])
        self._loop_subs: dict[str, Any] = {}
        self._deferred = [t for t in self.topics if t.name == C.GROUND_TRUTH.name
                          and p['defer_ground_truth']]
        for topic in self.topics:
            if topic not in self._deferred:
                sub = self._subscribe(topic)
                if topic.name in LOOP_TOPICS:
                    self._loop_subs[topic.name] = sub
        self._matched_since: float | None = None
        self._match_t0 = time.monotonic()
        self._match_timer = (self.create_timer(0.05, self._check_matched,
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))
                             if self._deferred else None)
        # steady clock: the flush must not depend on /clock (use_sim_time) ever arriving
        self._flush_timer = self.create_timer(float(p['flush_period_s']), self.bag.flush,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.started = time.monotonic()
        self.get_logger().info(
            f'recording {len(self.topics)} topics to {out} (chunk {p["chunk_bytes"]} B, '
            f'flush every {p["flush_period_s"]} s)')

    def _subscribe(self, topic: Topic) -> Any:
        qos = topic.qos()
        qos.depth = max(qos.depth, self._depth)
        sub = self.create_subscription(topic.type, topic.name, self._callback(topic), qos,
                                       raw=True)
        self._subs.append(sub)
        return sub

    def _check_matched(self) -> None:
        """Subscribe to the deferred topics (sim/ground_truth) once the loop topics have
        publishers, or after the timeout."""
        if not self._deferred:
            return
        now = time.monotonic()
        missing = [n for n, s in self._loop_subs.items() if s.get_publisher_count() < 1]
        if missing:
            self._matched_since = None
            if now - self._match_t0 < self._match_timeout_s:
                return
            why = (f'after {self._match_timeout_s:g} s without a publisher on '
                   f'{", ".join(missing)}')
        else:
            if self._matched_since is None:
                self._matched_since = now
            if now - self._matched_since < _MATCH_SETTLE_S:
                return
            why = f'all {len(self._loop_subs)} loop topics matched'
        deferred, self._deferred = self._deferred, []
        if self._match_timer is not None:
            self._match_timer.cancel()  # (not destroyed inside its own callback)
        for topic in deferred:
            self._subscribe(topic)
        self.get_logger().info(f'subscribed to {", ".join(t.name for t in deferred)} '
                               f'({why}, {now - self._match_t0:.2f} s after start)')

    def _callback(self, topic: Topic) -> Any:
        bag, now = self.bag, self._now
        qos = [contract_qos(topic.reliable, topic.depth, topic.transient_local)]
        name = self.resolve_topic_name(topic.name)
        conn = None

        def cb(data: bytes) -> None:
            nonlocal conn
            t = now()
            if conn is None:
                conn = bag.add_topic(name, topic.type_name, qos)
            bag.write(conn, t, data)

        if topic.name not in EXPECT_TOPICS:
            return cb
        stamps = self._stamps.setdefault(topic.name, set())

        def cb_sample(data: bytes) -> None:
            cb(data)
            stamps.add(bytes(data[4:12]))  # header.stamp, right after the CDR header

        return cb_sample

    def complete(self) -> bool:
        """Every per-sample topic holds ``expect_samples`` distinct samples (less the ones
        it has fewer of by design: no ``applied_current`` interval after the last sample)."""
        n = self.expect_samples
        return all(len(s) >= n - EXPECT_TOPICS[name] for name, s in self._stamps.items())

    def drain(self, executor: Any, stop: list[int], quiet_s: float = 0.2,
              max_s: float = 1.0, expect_max_s: float = EXPECT_DRAIN_S) -> None:
        """Keep recording what is already on its way until ``quiet_s`` without a message
        (at most ``max_s``; a second signal ends it at once).

        With ``expect_samples``, until every per-sample topic holds that many (at most
        ``expect_max_s``): samples dropped on the way (a full transport queue while this
        process lagged) are repaired from the writers' history, and for the last ones, with
        no later sample to show the gap, only the writer's periodic heartbeat (3 s in Fast
        DDS) starts the repair."""
        t0 = time.monotonic()
        last, quiet_since = sum(self.bag.counts.values()), t0
        while len(stop) < 2 and rclpy.ok():
            executor.spin_once(timeout_sec=0.02)
            now = time.monotonic()
            n = sum(self.bag.counts.values())
            if n != last:
                last, quiet_since = n, now
            complete = self.complete()
            if now - t0 >= (max_s if complete else expect_max_s):
                break
            if complete and now - quiet_since >= quiet_s:
                break

    def done(self) -> bool:
        return self.stop_after_s > 0.0 and time.monotonic() - self.started >= self.stop_after_s

    def close(self) -> None:
        """Stop recording and write the summary and metadata.yaml (idempotent)."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if not self.bag.closed:
            self.bag.close()
            total = sum(self.bag.counts.values())
            per = ', '.join(f'{k} {v}' for k, v in sorted(self.bag.counts.items()))
            self.get_logger().info(f'closed {self.bag_path}: {total} messages ({per})')


def main(args: list[str] | None = None) -> None:
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    # Our own SIGINT/SIGTERM handlers only set a flag: the bag is never closed from inside a
    # callback, and both signals end with the same clean close (summary + metadata.yaml).
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        stop.append(signum)

    prev = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    code = 0
    try:
        try:
            node = RecorderNode()
        except (ValueError, BagError, ParameterException) as err:
            rclpy.logging.get_logger('eha_recorder').fatal(f'invalid configuration: {err}')
            code = 2
            return
        executor = EventsExecutor()
        executor.add_node(node)
        # EventsExecutor.spin() without a timeout never fires timers: loop on spin_once.
        while not stop and rclpy.ok() and not node.done():
            executor.spin_once(timeout_sec=0.05)
        # messages DDS already delivered (e.g. the last commands of a run) go in the bag too
        node.drain(executor, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
        for s, h in prev.items():
            signal.signal(s, h)
        if code:
            sys.exit(code)


if __name__ == '__main__':  # pragma: no cover
    main()
