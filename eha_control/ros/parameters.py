"""``eha_control.params`` as ROS 2 parameters — written once, used by every node.

* ``descriptor(spec)`` turns a ``Spec`` into a ``ParameterDescriptor`` (description with unit
  and allowed range, ``FloatingPointRange``/``IntegerRange`` for numbers, ``read_only``).
* ``declare_schema(node, section)`` validates the node's parameter overrides (params files and
  ``-p``) with ``params.check`` *before* declaring, so a bad value is reported in this
  package's words (parameter, file, allowed range) rather than as an rclpy exception, then
  declares every parameter of the section and returns the validated ``{name: value}``.
* ``declare_extras`` does the same for the node-local parameters (``params.node_local``).
* the same ``check`` guards live changes (``guard_live_changes``).

A configuration error raises ``ConfigError``; ``eha_control.ros.runtime.run_node`` logs it as
fatal and returns exit code 2.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

from eha_control import params as P
from eha_control.params.node_local import Extra

__all__ = ['ConfigError', 'declare_extras', 'declare_schema', 'descriptor',
           'guard_live_changes', 'param_sources']


_FMAX = sys.float_info.max


_I64 = 2**63 - 1


#: parameters every rclpy node may have that are not ours
_STANDARD = ('use_sim_time', 'start_type_description_service')


class ConfigError(RuntimeError):
    """The node cannot start with this configuration (message names parameter and source)."""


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
    """Validate overrides, declare every ``SCHEMA[section]`` parameter; return the values.

    Each ``--params-file`` is checked whole with ``params.load_params`` (every section: the
    file is one configuration), so a bad value for another node stops this one too.  A
    section for no node of this package (``params.PACKAGE_NODES``: eha_sim, eha_controller,
    eha_reference, eha_driver, eha_recorder; eha_composed's nodes have these names, and the
    driver may run as eha_sim) is logged as a warning at start-up, naming the closest node:
    ROS applies only the sections that match a node and ignores the rest, so a typo such as
    ``eha_controler:`` would otherwise run the defaults unseen.  It is a warning, not an
    error, because a robot's params file may configure other packages' nodes too (the
    ``eha`` commands refuse it).  Section keys follow rcl: ``/**`` and other wildcards are
    shared (their values apply to every node of this package that declares them), and a
    namespace (``/ns/eha_sim``, or nested ``ns: {eha_sim: ...}``) is not matched, so the
    file's ``/ns/eha_sim`` is checked as eha_sim's section whatever namespace this node is
    in (rcl itself applies it only to a node in ``/ns``).
    """
    specs = P.SCHEMA[section]
    files, cli = param_sources(args)
    # 1. the files themselves (every section: the file is one configuration)
    for f in files:
        foreign: list[str] = []
        try:
            P.load_params(f, foreign=foreign)
        except P.ParamError as exc:
            raise ConfigError(str(exc)) from None
        for problem in foreign:
            node.get_logger().warning(f'{problem} (ROS ignores that section)')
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
