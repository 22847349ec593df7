"""The rclpy runtime every node of this package shares.

* ``run_node`` / ``run_nodes``: the Jazzy main-loop idiom with the ``EventsExecutor`` (looping
  on ``spin_once(timeout_sec=...)``: its ``spin()`` never fires timers in rclpy 7.1.6), signals
  as flags, ``gc.freeze()``, exit code 2 for a ``ConfigError``.
* ``apply_realtime_priority``: SCHED_FIFO for every thread of the process.
* ``Throttle``: a per-key log rate limit that costs nothing when it suppresses.
* ``diagnostic_array``: one ``/diagnostics`` status named after the node.
* ``take_clock``: the one copy of the lockstep ``/clock`` workaround.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from eha_control.params.node_local import REALTIME_PRIORITY
from eha_control.ros.parameters import ConfigError, param_sources

__all__ = ['ConfigError', 'Throttle', 'apply_realtime_priority', 'diagnostic_array', 'run_node',
           'run_nodes', 'take_clock', 'writer_known']


def writer_known(node: Any, topic_name: str) -> bool:
    """The graph holds a writer of ``topic_name`` (resolved in the node's namespace and
    remappings): a subscription created now matches it at once, where one created before
    its participant has discovered the writer drops that writer's first messages until
    discovery catches up (the start-up handshake waits for this)."""
    return node.count_publishers(node.resolve_topic_name(topic_name)) >= 1


def take_clock(node: Any) -> Callable[[Any], None]:
    """Lockstep: drop the node's own ``/clock`` subscription and return its clock setter.

    rclpy's time source subscribes every ``use_sim_time`` node to ``/clock``; the nodes of the
    loop know the sample time already (the sim publishes it, the controller and the reference
    read it from what they receive), so that reader is one more delivery per tick on the
    loop's critical path.  rclpy 7.1.6 has no public switch for it: the private subscription
    is destroyed here and the node sets its clock with the returned ``clock_callback``.
    """
    ts = node._time_source  # noqa: SLF001
    sub = getattr(ts, '_clock_sub', None)
    if sub is not None:
        node.destroy_subscription(sub)
        ts._clock_sub = None  # noqa: SLF001
    return ts.clock_callback


def apply_realtime_priority(nodes: Sequence[Any], logger: Any) -> int:
    """SCHED_FIFO at the largest ``realtime_priority`` of ``nodes`` for every thread of this
    process (called once the executor exists, so its threads and the DDS ones are there);
    the priority applied, or 0 (none asked, lockstep, or refused: warned)."""
    prio = 0
    for n in nodes:
        if n.has_parameter(REALTIME_PRIORITY.name) and not n.get_parameter('use_sim_time').value:
            prio = max(prio, int(n.get_parameter(REALTIME_PRIORITY.name).value))
    if prio <= 0:
        return 0
    tids = sorted(int(t) for t in os.listdir('/proc/self/task')) if os.path.isdir(
        '/proc/self/task') else [0]
    param = os.sched_param(prio)
    try:
        for tid in tids:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:  # a thread that ended meanwhile
                continue
    except (OSError, AttributeError) as exc:
        for tid in tids:  # all or nothing: a half-FIFO process would be worse than none
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        logger.warning(f'realtime_priority {prio}: SCHED_FIFO refused ({exc}); running with '
                       'normal scheduling (grant CAP_SYS_NICE or an rtprio limit in '
                       '/etc/security/limits.conf)')
        return 0
    logger.info(f'realtime_priority: {len(tids)} threads under SCHED_FIFO {prio}')
    return prio


class Throttle:
    """Per-key log rate limit, checked *before* calling the logger.

    rclpy's own ``throttle_duration_sec`` inspects the caller's frame and source file on
    every call, throttled or not (~60 us): at 1 kHz that alone makes a late loop later.
    Use ``if self.throttle('key'): self.get_logger().warning(f'...')``.
    """

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_ns = int(period_s * 1e9)
        self._last: dict[str, int] = {}

    def __call__(self, key: str) -> bool:
        now = time.monotonic_ns()
        last = self._last.get(key)
        if last is not None and now - last < self.period_ns:
            return False
        self._last[key] = now
        return True


def diagnostic_array(node: Any, message: str, values: dict[str, Any], ok: bool = True) -> Any:
    """A one-status ``DiagnosticArray`` named after the node (for ``/diagnostics``)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    st = DiagnosticStatus(name=f'{node.get_name()}: loop', hardware_id=node.get_name(),
                          message=message)
    st.level = DiagnosticStatus.OK if ok else DiagnosticStatus.WARN
    st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    arr = DiagnosticArray(status=[st])
    arr.header.stamp = node.get_clock().now().to_msg()
    return arr


def run_node(factory: Callable[..., Any], args: Sequence[str] | None = None,
             logger_name: str = 'eha') -> int:
    """Init, build the node, spin the EventsExecutor until shutdown; Jazzy idiom; exit code.

    ``factory(args=...)`` builds the node; a ``ConfigError`` it raises is logged as fatal
    and gives exit code 2.  A node may set ``node.exit_code``.
    """
    return run_nodes([factory], args, logger_name)


def _spin(executor: Any, nodes: list[Any], stop: list[int]) -> None:
    """``nodes`` on one EventsExecutor: real-time priority, the GC frozen, spin until a
    stop signal, rclpy shutdown or a node that ``finished``; then each node's ``drain``."""
    import rclpy

    for node in nodes:
        executor.add_node(node)
    applied = apply_realtime_priority(nodes, nodes[-1].get_logger())
    for node in nodes:
        node.realtime_priority_applied = applied
    if os.environ.get('EHA_GC_FREEZE', '1') != '0':
        # everything built so far (modules, node, messages) moves to the permanent
        # generation: a full collection at 1 kHz then scans only what the loop creates,
        # instead of a multi-millisecond pause that makes a tick late
        gc.collect()
        gc.freeze()
    watch = [n for n in nodes if hasattr(n, 'finished')]  #: nodes that can end the run
    while rclpy.ok() and not stop and not any(n.finished for n in watch):
        executor.spin_once(timeout_sec=0.1)
    for node in nodes:  # e.g. the recorder: what is already on its way goes in too
        drain = getattr(node, 'drain', None)
        if drain is not None:
            drain(executor, stop)


def _close(nodes: list[Any], old: dict[int, Any]) -> None:
    """Each node's ``close`` and ``destroy_node`` (the last built first), rclpy shut down,
    the stop signals ignored from here on."""
    import signal

    import rclpy

    for node in reversed(nodes):
        close = getattr(node, 'close', None)
        try:
            if close is not None:
                close()
        except KeyboardInterrupt:  # (a stop signal while closing: close the rest)
            pass
        node.destroy_node()
    rclpy.try_shutdown()
    # the process is done: a SIGINT/SIGTERM that arrives while the interpreter winds down
    # (eha run stopping a node that has just finished) must not turn a clean exit into a
    # death by signal.  (A handler of ours would not do: CPython resets Python-level
    # handlers to SIG_DFL when it finalises; an ignored signal stays ignored.)
    for sig in old:
        signal.signal(sig, signal.SIG_IGN)


def run_nodes(factories: Sequence[Callable[..., Any]], args: Sequence[str] | None = None,
              logger_name: str = 'eha') -> int:
    """``run_node`` for several nodes in one process: one context, one EventsExecutor.

    The nodes are built in order (a ``ConfigError`` from any of them: exit code 2, the ones
    already built are destroyed); the loop ends on SIGINT/SIGTERM, at rclpy shutdown or
    when any node sets ``finished``; then a node's ``drain(executor, stop)``, if it has one,
    spins on until it is done or a second signal arrives (``stop`` holds the signals).  The
    exit code is the largest ``exit_code`` of them.
    Between nodes of one process Fast DDS delivers intra-process: a publication reaches the
    subscriber's callback through the executor's queue, with no thread hand-off.
    """
    import faulthandler
    import signal

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    # SIGINT/SIGTERM only set a flag that the spin loop checks: rclpy's default handling
    # raises KeyboardInterrupt inside whatever callback is running, which the EventsExecutor
    # logs as a FATAL exception even though the shutdown is clean.
    stop = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop.append(signum)

    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. a params file rcl cannot parse
        files, _ = param_sources(args)
        where = ', '.join(files) if files else 'command line'
        rclpy.logging.get_logger(logger_name).fatal(
            f'{where}: cannot parse the ROS arguments / params file: {exc}')
        return 2
    nodes: list[Any] = []
    code = 0

    def exit_code() -> int:
        return max((int(getattr(n, 'exit_code', 0)) for n in nodes), default=0)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    # `kill -USR1 PID`: every thread's Python stack to stderr, the node running on; what a
    # node that does not stop is doing (the tests send it before they escalate to SIGTERM)
    faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
    executor = None
    try:
        for factory in factories:
            nodes.append(factory(args=args))
        executor = EventsExecutor()
        _spin(executor, nodes, stop)
        code = exit_code()
    except ConfigError as exc:
        rclpy.logging.get_logger(logger_name).fatal(f'invalid configuration: {exc}')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = exit_code()
    finally:
        # the executor lets go of every entity it holds in use before the nodes are
        # destroyed: held on, a publisher's QoS event handler was finalised only when the
        # executor was, after its publisher and rclpy were gone, and a node hung there at
        # exit (a fresh-clone CI run: the reference, in EventHandler.__exit__, killed -9)
        try:
            if executor is not None:
                executor.shutdown()
        finally:
            _close(nodes, old)
    return code
