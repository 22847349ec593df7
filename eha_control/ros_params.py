"""``eha_control.params.SCHEMA`` as ROS 2 parameters — written once, used by every node.

* ``descriptor(spec)`` turns a ``Spec`` into a ``ParameterDescriptor`` (description with unit
  and allowed range, ``FloatingPointRange``/``IntegerRange`` for numbers, ``read_only``).
* ``declare_schema(node, section)`` validates the node's parameter overrides (params files and
  ``-p``) with ``params.check`` *before* declaring, so a bad value is reported in this
  package's words (parameter, file, allowed range) rather than as an rclpy exception, then
  declares every parameter of the section and returns the validated ``{name: value}``.
* the same ``check`` guards live changes (``add_on_set_parameters_callback``).
* ``run_node`` is the Jazzy main-loop idiom with the ``EventsExecutor`` (looping on
  ``spin_once(timeout_sec=...)``: its ``spin()`` never fires timers in rclpy 7.1.6).

A configuration error raises ``ConfigError``; ``run_node`` logs it as fatal and returns exit
code 2.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from eha_control import params as P
from eha_control.node_params import REALTIME_PRIORITY, Extra  # (re-exported)

__all__ = [
    'ConfigError',
    'apply_realtime_priority',
    'Extra',
    'REALTIME_PRIORITY',
    'Throttle',
    'declare_extras',
    'declare_schema',
    'descriptor',
    'diagnostic_array',
    'param_sources',
    'run_node',
    'run_nodes',
]

_FMAX = sys.float_info.max
_I64 = 2**63 - 1
#: parameters every rclpy node may have that are not ours
_STANDARD = ('use_sim_time', 'start_type_description_service')


class ConfigError(RuntimeError):
    """The node cannot start with this configuration (message names parameter and source)."""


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


def descriptor(name: str, spec: P.Spec) -> Any:
    """``ParameterDescriptor`` for one schema entry."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    unit = f' [{spec.unit}]' if spec.unit else ''
    d = ParameterDescriptor(
        name=name,
        description=f'{spec.description}{unit}; {spec.range_text()}',
        read_only=spec.read_only,
        additional_constraints=f'{spec.range_text()}'
        + (' (lower bound excluded)' if spec.lo_open else ''),
    )
    if spec.type is float and not spec.choices:
        lo = -_FMAX if spec.lo == -math.inf else float(spec.lo)
        hi = _FMAX if spec.hi == math.inf else float(spec.hi)
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    elif spec.type is int and not spec.choices:
        lo = -_I64 if spec.lo == -math.inf else int(spec.lo)
        hi = _I64 if spec.hi == math.inf else int(spec.hi)
        step = 2 if spec.odd else 1
        d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=step)]
    return d


def param_sources(args: Sequence[str] | None) -> tuple[list[str], dict[str, str]]:
    """(params files, {name: '-p name:=value'}) found in the ``--ros-args`` of ``args``."""
    argv = list(sys.argv if args is None else args)
    files: list[str] = []
    cli: dict[str, str] = {}
    in_ros = False
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == '--ros-args':
            in_ros = True
        elif a == '--' and in_ros:
            in_ros = False
        elif in_ros and a == '--params-file' and i + 1 < len(argv):
            files.append(argv[i + 1])
            i += 1
        elif in_ros and a in ('-p', '--param') and i + 1 < len(argv):
            rule = argv[i + 1]
            name = rule.split(':=', 1)[0]
            name = name.split(':', 1)[1] if ':' in name else name  # node:name:=value
            cli[name] = f'-p {rule}'
            i += 1
        i += 1
    return files, cli


def _source(name: str, files: list[str], cli: dict[str, str]) -> str:
    if name in cli:
        return cli[name]
    return ', '.join(files) if files else '<parameter override>'


def declare_schema(node: Any, section: str, args: Sequence[str] | None,
                   extras: Sequence[Extra] = ()) -> dict[str, Any]:
    """Validate overrides, declare every ``SCHEMA[section]`` parameter; return the values."""
    specs = P.SCHEMA[section]
    files, cli = param_sources(args)
    # 1. the files themselves (every section: the file is one configuration)
    for f in files:
        try:
            P.load_params(f)
        except P.ParamError as exc:
            raise ConfigError(str(exc)) from None
    # 2. what this node actually received (file values for it and -p), by our rules
    overrides = getattr(node, '_parameter_overrides', {})
    extra_names = {e.name for e in extras}
    for name, param in overrides.items():
        if name in _STANDARD or name in extra_names or name.startswith('qos_overrides.'):
            continue
        if name not in specs and name not in cli and any(name in s for s in P.SCHEMA.values()):
            continue  # a shared /** value meant for another node
        try:
            P.check(section, name, param.value, _source(name, files, cli))
        except P.ParamError as exc:
            raise ConfigError(str(exc)) from None
    # 3. declare (values now known to be valid, so rclpy's own range check cannot trip)
    values: dict[str, Any] = {}
    for name, spec in specs.items():
        p = node.declare_parameter(name, spec.default, descriptor(name, spec))
        values[name] = p.value
    return values


def declare_extras(node: Any, extras: Sequence[Extra], args: Sequence[str] | None
                   ) -> dict[str, Any]:
    """Declare node-local parameters (checked against their bounds)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    files, cli = param_sources(args)
    out: dict[str, Any] = {}
    overrides = getattr(node, '_parameter_overrides', {})
    for e in extras:
        d = ParameterDescriptor(name=e.name, description=e.description, read_only=e.read_only)
        src = _source(e.name, files, cli)
        if e.name in overrides:
            v = overrides[e.name].value
            t = type(e.default)
            ok = isinstance(v, t) and not (t is not bool and isinstance(v, bool))
            if ok and t in (int, float):
                ok = (e.lo is None or v >= e.lo) and (e.hi is None or v <= e.hi)
            if not ok:
                rng = t.__name__ + (f' in [{e.lo:g}, {e.hi:g}]' if e.lo is not None
                                    and e.hi is not None else '')
                msg = f'{src}: {node.get_name()}.{e.name} = {v!r} is not allowed: expected {rng}'
                raise ConfigError(msg)
        if isinstance(e.default, float) and e.lo is not None and e.hi is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(e.lo),
                                                         to_value=float(e.hi), step=0.0)]
        elif isinstance(e.default, int) and not isinstance(e.default, bool) and (
                e.lo is not None and e.hi is not None):
            d.integer_range = [IntegerRange(from_value=int(e.lo), to_value=int(e.hi), step=1)]
        out[e.name] = node.declare_parameter(e.name, e.default, d).value
    return out


def guard_live_changes(node: Any, section: str,
                       apply: Callable[[dict[str, Any]], None] | None = None) -> None:
    """Reject live changes that ``params.check`` rejects; hand accepted ones to ``apply``."""
    from rcl_interfaces.msg import SetParametersResult

    specs = P.SCHEMA[section]

    def on_set(parameters: list[Any]) -> Any:
        for p in parameters:
            if p.name in specs:
                try:
                    P.check(section, p.name, p.value, 'set_parameters')
                except P.ParamError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(parameters: list[Any]) -> None:
        changed = {p.name: p.value for p in parameters if p.name in specs}
        if changed and apply is not None:
            apply(changed)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def run_node(factory: Callable[..., Any], args: Sequence[str] | None = None,
             logger_name: str = 'eha') -> int:
    """Init, build the node, spin the EventsExecutor until shutdown; Jazzy idiom; exit code.

    ``factory(args=...)`` builds the node; a ``ConfigError`` it raises is logged as fatal
    and gives exit code 2.  A node may set ``node.exit_code``.
    """
    return run_nodes([factory], args, logger_name)


def run_nodes(factories: Sequence[Callable[..., Any]], args: Sequence[str] | None = None,
              logger_name: str = 'eha') -> int:
    """``run_node`` for several nodes in one process: one context, one EventsExecutor.

    The nodes are built in order (a ``ConfigError`` from any of them: exit code 2, the ones
    already built are destroyed); the loop ends on SIGINT/SIGTERM, at rclpy shutdown or
    when any node sets ``finished``.  The exit code is the largest ``exit_code`` of them.
    Between nodes of one process Fast DDS delivers intra-process: a publication reaches the
    subscriber's callback through the executor's queue, with no thread hand-off.
    """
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
    try:
        for factory in factories:
            nodes.append(factory(args=args))
        executor = EventsExecutor()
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
        code = exit_code()
    except ConfigError as exc:
        rclpy.logging.get_logger(logger_name).fatal(f'invalid configuration: {exc}')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = exit_code()
    finally:
        for node in reversed(nodes):
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return code
