"""``eha_recorder`` — records every contract topic to a rosbag2 bag folder in MCAP storage.

Raw (serialized) subscriptions on every topic of ``eha_msgs_py.contract.TOPICS`` (which
includes ``/diagnostics`` and ``/clock``), written as received into an MCAP file through
rosbags (ros2msg schemas embedded, so Foxglove and ``ros2 bag`` can open it).  A topic
appears in the bag from its first message.  The log time of a message is its receive time on
the recorder's clock (system time unless ``use_sim_time``).

**Every sample.**  The series topics (``SERIES_TOPICS``: M samples per message) are counted
sample by sample as they arrive (``eha_control.bag.ledger``):

* the readers keep **all** history (``queue_depth`` 0, the default): a recorder that falls
  behind holds every message DDS delivered until it has written it, instead of the newest
  ``depth`` ones (a keep-last reader drops the oldest unwritten messages when a burst
  arrives after a stall: that, and the writers' history, is where issue 12's bags lost
  their samples).  What DDS could not deliver at all (the writer's history,
  ``WRITER_HISTORY_S`` of messages, overwritten before this reader got them) is reported by DDS
  (``message_lost``) and counted too;
* **loss** shows as a gap in a topic's sample stamps (a reliable reader gets each writer's
  messages in order, so a hole is never filled later): an ERROR line at once (then at most
  once a second) with the counts by topic, an ERROR status on ``/diagnostics`` (which the bag
  records), and the counts in the bag's ``custom_data`` (``eha.recorder_summary``);
* **lag** (realtime): receive time minus the stamp of the message's newest sample.  Above
  ``lag_warn_s`` a warning (at most once a second); above half of what the writers' history
  covers (``WRITER_HISTORY_S``, at least ``WRITER_DEPTH`` messages) an ERROR: samples are about to be lost.  A
  lagging recorder also loses the tail of a node that crashes (its writer takes the samples it
  has not delivered with it), so the lag is reported (p50/p99/max) as well as the loss;
* **scheduling**: SCHED_FIFO nodes that keep the machine busy starve a normal process
  (issue 12: 2962 of 4815 samples missing).  ``realtime_priority`` puts every thread of the
  recorder under SCHED_FIFO; ``eha run`` sets it below the loop nodes' priority when they
  take one (``eha_control.params.node_local.recorder_priority``), so the recorder never
  delays the loop and nothing else delays the recorder.

Crash safety: SIGINT / SIGTERM close the bag (summary + ``metadata.yaml``) once the messages
already on their way are in (recording goes on until 0.2 s without a message, at most 1 s;
with ``expect_samples`` until every series topic holds that many samples, at most 4 s; a
second signal closes at once).  After SIGKILL ``eha bag repair DIR`` rebuilds it; at most the
chunk being filled is lost — a chunk is closed every ``chunk_bytes`` or every
``flush_period_s``, whichever comes first.

Parameters: ``eha_control.params.node_local.RECORDER_EXTRAS`` (all read-only), among them
``params_file`` (stored in the bag; its ``eha_sim.rate_hz`` and ``samples_per_message`` give
the sample period the series are checked against) and ``expect_samples``.

Start-up: the sim publishes sample 0 only once it counts the recorder's ``sim/ground_truth``
subscription (``eha_sim.wait_for_subscribers``), but it cannot see the recorder's readers of
the controller's topics, and a lockstep run can be over before discovery has matched them.
So the recorder subscribes to ``sim/ground_truth`` last: once every loop topic
(``LOOP_TOPICS``) it records has a publisher matched for ``_MATCH_SETTLE_S``, or after
``match_timeout_s`` (default 10 s: a plant without some of them), and says which.
``eha run`` sets ``defer_ground_truth: false``: there every writer of the loop waits for the
recorder's readers before its first message (``wait_for_readers``), so it subscribes to
everything at once.
"""

from __future__ import annotations

import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from eha_control.bag import BagError, BagWriter, contract_qos
from eha_control.bag.ledger import SIM_TIME_MAX_NS, SampleLedger
from eha_control.params.node_local import RECORDER_EXTRAS
from eha_control.ros.parameters import ConfigError, declare_extras
from eha_control.ros.runtime import Throttle, diagnostic_array, run_node
from eha_msgs_py import contract as C
from eha_msgs_py.cdr import trajectory_span
from eha_msgs_py.contract import TOPICS, Topic

__all__ = ['LOOP_TOPICS', 'RecorderNode', 'default_bag_dir', 'main', 'run_timing']

#: topics whose publishers the recorder waits for before subscribing to sim/ground_truth
LOOP_TOPICS = (C.JOINT_STATE_SERIES.name, C.VALVE_COMMAND.name, C.APPLIED_CURRENT.name,
               C.CONTROLLER_STATE.name, C.REFERENCE.name)
#: longest wait on stop for expect_samples (covers one Fast DDS heartbeat period, 3 s)
EXPECT_DRAIN_S = 4.0
_MATCH_SETTLE_S = 0.5  #: as the monitor: time for the writers to discover our readers too
_SUMMARY_KEY = 'eha.recorder_summary'


def default_bag_dir(root: str | Path = 'bags') -> Path:
    """A fresh folder name ``<root>/eha_<UTC yyyymmdd_HHMMSS>`` (suffixed if it exists)."""
    stamp = datetime.now(timezone.utc).strftime('%Y%m%d_%H%M%S')
    base = Path(root) / f'eha_{stamp}'
    path, i = base, 1
    while path.exists():
        path = base.with_name(f'{base.name}_{i}')
        i += 1
    return path


def run_timing(params_file: str, overrides: str) -> tuple[int, int, list[str]]:
    """(sample period [ns], samples per message, problems) of the run the recorder records:
    ``params_file`` (or the package defaults) with the run's ``;``-separated overrides.
    ``ConfigError`` if the file cannot be used; an override that does not apply is a problem
    (returned, to be logged), not an error: the nodes are its judges."""
    from eha_control.params import ParamError, load_params, parse_override

    try:
        values = load_params(params_file or None, foreign=[])
    except ParamError as exc:
        msg = f'parameter eha_recorder.params_file = {params_file!r}: {exc}'
        raise ConfigError(msg) from None
    problems = []
    for text in (t for t in overrides.split(';') if t):
        try:
            parse_override(text, values, node_local=True)
        except ParamError as exc:
            problems.append(f'override {text!r} not applied: {exc}')
    sim = values['eha_sim']
    return round(1e9 / sim['rate_hz']), int(sim['samples_per_message']), problems


def _chosen_topics(names: list[str]) -> list[Topic]:
    wanted = [t for t in (names or []) if t]
    known = {t.name: t for t in TOPICS}
    unknown = [t for t in wanted if t not in known]
    if unknown:
        msg = (f'parameter eha_recorder.topics: unknown topic(s) {unknown}; contract topics '
               f'are {sorted(known)}')
        raise ConfigError(msg)
    return [known[n] for n in wanted] if wanted else list(TOPICS)


def _open_bag(p: dict[str, Any], custom: dict[str, str]) -> tuple[BagWriter, Path]:
    out = Path(p['output_dir']) if p['output_dir'] else default_bag_dir()
    if p['params_file']:
        try:
            custom['eha.params_yaml'] = Path(p['params_file']).read_text()
            custom['eha.params_file'] = str(p['params_file'])
        except OSError as err:
            msg = f"parameter eha_recorder.params_file: cannot read {p['params_file']}: {err}"
            raise ConfigError(msg) from None
    if p['overrides']:
        custom['eha.overrides'] = str(p['overrides'])
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        return BagWriter(out, chunk_bytes=int(p['chunk_bytes']), custom_data=custom), out
    except (BagError, OSError) as err:
        msg = f'parameter eha_recorder.output_dir = {str(out)!r}: {err}'
        raise ConfigError(msg) from None


def _scheduling() -> str:
    """This process's scheduling policy and priority, as the kernel has it."""
    try:
        pol = os.sched_getscheduler(0)
        prio = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        return 'unknown'
    name = {getattr(os, 'SCHED_FIFO', -1): 'SCHED_FIFO', getattr(os, 'SCHED_RR', -1):
            'SCHED_RR', getattr(os, 'SCHED_OTHER', -1): 'SCHED_OTHER'}.get(pol, str(pol))
    return f'{name} {prio}' if prio else name


class RecorderNode(Node):
    """Raw subscriptions -> ``BagWriter`` + ``SampleLedger`` (see the module doc); everything
    happens in the executor's thread."""

    def __init__(self, args: list[str] | None = None, **kwargs: Any) -> None:
        super().__init__('eha_recorder', **kwargs)
        self.p = p = declare_extras(self, RECORDER_EXTRAS, args)
        self.exit_code = 0
        self.throttle = Throttle(1.0)
        self.topics = _chosen_topics(list(p['topics']))
        self.dt_ns, self.batch, problems = run_timing(p['params_file'], p['overrides'])
        for text in problems:
            self.get_logger().warning(text)
        self.ledger = SampleLedger(self.dt_ns)
        self.lost: dict[str, int] = {}  #: messages DDS reported lost, by topic
        self.malformed: dict[str, int] = {}  #: series messages the span reader refused
        self.expect_samples = int(p['expect_samples'])
        self.stop_after_s = float(p['stop_after_s'])
        self._lag_warn_ns = int(p['lag_warn_s'] * 1e9)
        #: what the writers' history covers: WRITER_HISTORY_S, at least WRITER_DEPTH messages
        #: of M samples
        self.cover_ns = max(round(C.WRITER_HISTORY_S * 1e9), C.WRITER_DEPTH * self.batch
                            * self.dt_ns)
        custom = {'eha.recorder': f"chunk_bytes={p['chunk_bytes']} flush_period_s="
                  f"{p['flush_period_s']} queue_depth={p['queue_depth']} (0: keep all)",
                  'eha.node_namespace': self.get_namespace(),
                  'eha.sample_period_ns': str(self.dt_ns),
                  'eha.samples_per_message': str(self.batch)}
        if self.expect_samples:
            custom['eha.expect_samples'] = str(self.expect_samples)
        self.bag, self.bag_path = _open_bag(p, custom)
        sim = bool(self.get_parameter('use_sim_time').value)
        clock = self.get_clock()
        self._now = (lambda: clock.now().nanoseconds) if sim else time.time_ns
        self._subscribe_all()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._match_timer = (self.create_timer(0.05, self._check_matched, clock=steady)
                             if self._deferred else None)
        # steady clock: the flush must not depend on /clock (use_sim_time) ever arriving
        self._flush_timer = self.create_timer(float(p['flush_period_s']), self.bag.flush,
                                              clock=steady)
        self.pub_diag = self.create_publisher(C.DIAGNOSTICS.type, C.DIAGNOSTICS.name,
                                              C.DIAGNOSTICS.qos())
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.started = time.monotonic()
        self.get_logger().info(
            f'recording {len(self.topics)} topics to {self.bag_path} (chunk {p["chunk_bytes"]} '
            f'B, flush every {p["flush_period_s"]} s, reader history '
            f'{"keep all" if not p["queue_depth"] else p["queue_depth"]}); series at '
            f'{self.dt_ns * 1e-6:g} ms, {self.batch} samples per message (the writers\' history '
            f'covers {self.cover_ns * 1e-9:g} s)')

    # -- subscriptions ------------------------------------------------------------------
    def _subscribe_all(self) -> None:
        self._subs: list[Any] = []
        self._loop_subs: dict[str, Any] = {}
        self._deferred = [t for t in self.topics if t.name == C.GROUND_TRUTH.name
                          and self.p['defer_ground_truth']]
        for topic in self.topics:
            if topic not in self._deferred:
                sub = self._subscribe(topic)
                if topic.name in LOOP_TOPICS:
                    self._loop_subs[topic.name] = sub
        self._matched_since: float | None = None
        self._match_t0 = time.monotonic()

    def _subscribe(self, topic: Topic) -> Any:
        from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
        from rclpy.qos import HistoryPolicy

        qos = topic.qos()
        depth = int(self.p['queue_depth'])
        if depth:
            qos.depth = max(qos.depth, depth)
        else:
            qos.history = HistoryPolicy.KEEP_ALL
        cb = self._callback(topic)

        def on_lost(info: Any) -> None:
            self._on_lost(topic.name, int(info.total_count_change))

        try:
            sub = self.create_subscription(
                topic.type, topic.name, cb, qos, raw=True,
                event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost))
        except UnsupportedEventTypeError:  # an rmw without the event: gaps still show loss
            sub = self.create_subscription(topic.type, topic.name, cb, qos, raw=True)
        self._subs.append(sub)
        return sub

    def _check_matched(self) -> None:
        """Subscribe to the deferred topics (sim/ground_truth) once the loop topics have
        publishers, or after the timeout."""
        if not self._deferred:
            return
        now = time.monotonic()
        missing = [n for n, s in self._loop_subs.items() if s.get_publisher_count() < 1]
        timeout = float(self.p['match_timeout_s'])
        if missing:
            self._matched_since = None
            if now - self._match_t0 < timeout:
                return
            why = f'after {timeout:g} s without a publisher on {", ".join(missing)}'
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

        def write(t: int, data: bytes) -> None:
            nonlocal conn
            if conn is None:
                conn = bag.add_topic(name, topic.type_name, qos)
            bag.write(conn, t, data)

        if topic.name in C.SERIES_TOPICS:
            return self._series_callback(topic.name, write)
        return lambda data: write(now(), data)

    def _series_callback(self, name: str, write: Any) -> Any:
        """``write`` plus the ledger: count the samples, see the gaps and the lag."""
        ledger, now = self.ledger, self._now
        led = ledger.topic(name)
        add, dt, warn_ns = ledger.add, self.dt_ns, self._lag_warn_ns

        def cb(data: bytes) -> None:
            t = now()
            write(t, data)
            try:
                stamp, n = trajectory_span(data)
            except C.ContractError as exc:  # (written as received all the same)
                self._on_malformed(name, exc)
                return
            if add(led, stamp, n, t):
                self._on_gap(name)
            if stamp >= SIM_TIME_MAX_NS and t - stamp - (n - 1) * dt > warn_ns:
                self._on_lag(name, t - stamp - (n - 1) * dt)

        return cb

    # -- saying so ----------------------------------------------------------------------
    def _loss_text(self) -> str:
        missing = {k: v for k, v in self.ledger.missing_by_topic().items() if v}
        lost = {k: v for k, v in self.lost.items() if v}
        parts = [f'{sum(missing.values())} samples missing in the stamp sequences ('
                 + ', '.join(f'{k} {v}' for k, v in missing.items()) + ')'] if missing else []
        if lost:
            parts.append('DDS reported ' + ', '.join(f'{k} {v}' for k, v in lost.items())
                         + ' messages lost before they reached this reader (the writers\' '
                         'history no longer held them)')
        return '; '.join(parts)

    def _on_gap(self, name: str) -> None:
        if self.throttle('loss'):
            self.get_logger().error(f'SAMPLES LOST (bag incomplete): {self._loss_text()}; '
                                    f'newest gap on {name}')

    def _on_lost(self, name: str, count: int) -> None:
        self.lost[name] = self.lost.get(name, 0) + count
        if name in self.ledger.topics:
            self.ledger.lost(self.ledger.topics[name], count)
        if self.throttle('loss'):
            self.get_logger().error(f'MESSAGES LOST (bag incomplete): {self._loss_text()}')

    def _on_malformed(self, name: str, exc: Exception) -> None:
        self.malformed[name] = self.malformed.get(name, 0) + 1
        if self.throttle(f'malformed_{name}'):
            self.get_logger().warning(f'{name}: a message the recorder cannot count '
                                      f'({self.malformed[name]} so far; kept in the bag): {exc}')

    def _on_lag(self, name: str, lag_ns: int) -> None:
        if lag_ns > self.cover_ns // 2:
            if self.throttle('lag_error'):
                self.get_logger().error(
                    f'recorder lag {lag_ns * 1e-6:.0f} ms on {name}: past half of the '
                    f'{self.cover_ns * 1e-6:.0f} ms the writers\' history covers; samples will '
                    'be lost (give the recorder CPU: realtime_priority, fewer messages)')
        elif self.throttle('lag'):
            self.get_logger().warning(
                f'recorder lag {lag_ns * 1e-6:.1f} ms on {name} (> lag_warn_s '
                f'{self._lag_warn_ns * 1e-6:g} ms); the writers\' history covers '
                f'{self.cover_ns * 1e-6:.0f} ms')

    def summary(self) -> dict[str, Any]:
        """What the recorder saw: the ledger, DDS losses, scheduling (``eha.recorder_summary``)."""
        out = self.ledger.summary()
        out.update({'lost_messages_dds': dict(sorted(self.lost.items())),
                    'malformed_messages': dict(sorted(self.malformed.items())),
                    'messages_written': dict(sorted(self.bag.counts.items())),
                    'samples_per_message': self.batch,
                    'writer_history_covers_s': self.cover_ns * 1e-9,
                    'lag_warn_s': self._lag_warn_ns * 1e-9,
                    'realtime_priority': int(self.p['realtime_priority']),
                    'realtime_priority_applied': getattr(self, 'realtime_priority_applied', 0),
                    'scheduling': _scheduling(),
                    'complete': not self._loss_text()})
        return out

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        s = self.summary()
        loss = self._loss_text()
        lag = s['lag_s'] or {}
        values = {'samples': json.dumps({k: v['samples'] for k, v in s['topics'].items()}),
                  'missing_by_topic': json.dumps(s['missing_by_topic']),
                  'lost_messages_dds': json.dumps(s['lost_messages_dds']),
                  'lag_p50_s': lag.get('p50'), 'lag_p99_s': lag.get('p99'),
                  'lag_max_s': lag.get('max'), 'scheduling': s['scheduling']}
        arr = diagnostic_array(self, f'SAMPLES LOST: {loss}' if loss else 'recording', values)
        st = arr.status[0]
        if loss:
            st.level = DiagnosticStatus.ERROR
        elif lag.get('p99') is not None and lag['p99'] > self._lag_warn_ns * 1e-9:
            st.level = DiagnosticStatus.WARN
            st.message = f'recording; lag p99 {lag["p99"] * 1e3:.0f} ms'
        self.pub_diag.publish(arr)

    # -- the end ------------------------------------------------------------------------
    def complete(self) -> bool:
        """Every series topic holds ``expect_samples`` distinct samples."""
        return self.ledger.complete(self.expect_samples)

    def drain(self, executor: Any, stop: list[int], quiet_s: float = 0.2,
              max_s: float = 1.0, expect_max_s: float = EXPECT_DRAIN_S) -> None:
        """Keep recording what is already on its way until ``quiet_s`` without a message
        (at most ``max_s``; a second signal ends it at once).

        With ``expect_samples``, until every series topic holds that many (at most
        ``expect_max_s``): samples dropped on the way are repaired from the writers' history,
        and for the last ones, with no later sample to show the gap, only the writer's
        periodic heartbeat (3 s in Fast DDS) starts the repair."""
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

    @property
    def finished(self) -> bool:
        """``stop_after_s`` has passed (``run_node`` ends the spin)."""
        return self.stop_after_s > 0.0 and time.monotonic() - self.started >= self.stop_after_s

    def close(self) -> None:
        """Stop recording; write the summary into the bag and close it (idempotent)."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self.bag.closed:
            return
        s = self.summary()
        self.bag.set_custom_data(_SUMMARY_KEY, json.dumps(s, sort_keys=True))
        self.bag.close()
        total = sum(self.bag.counts.values())
        per = ', '.join(f'{k} {v}' for k, v in sorted(self.bag.counts.items()))
        lag = s['lag_s']
        lag_text = (f'; lag p50/p99/max {lag["p50"] * 1e3:.1f}/{lag["p99"] * 1e3:.1f}/'
                    f'{lag["max"] * 1e3:.1f} ms' if lag else '')
        samples = ', '.join(f'{k} {v["samples"]}' for k, v in s['topics'].items())
        self.get_logger().info(f'closed {self.bag_path}: {total} messages ({per}); samples '
                               f'({samples}){lag_text}; {s["scheduling"]}')
        loss = self._loss_text()
        if loss:
            self.get_logger().error(f'the bag is INCOMPLETE: {loss}')


def main(args: list[str] | None = None) -> int:
    """The ``eha_recorder_node`` console script."""
    return run_node(lambda args: RecorderNode(args=args), args, 'eha_recorder')


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
