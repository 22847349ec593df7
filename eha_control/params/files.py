"""Params files: ROS 2 params YAML into validated ``{node: {name: value}}``, and ``--set``.

One params file configures every node: ``eha_sim:``, ``eha_controller:``, ``eha_reference:``
sections with ``ros__parameters:``, shared values under ``/**:``; every value is checked
against ``eha_control.params.schema``.  Pure Python: no rclpy import.

Bad input never runs silently: a file that cannot be read, is not UTF-8 text, is binary,
empty, not a mapping, has a duplicate key (PyYAML and rcl would both keep the last one
without a word), a section for no node of this package (ROS ignores it, so a typo such as
``eha_controler:`` would run the defaults) or a bad value raises ``ParamError`` with one line
that names the file and the section, key or line.
"""

from __future__ import annotations

import re
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

import yaml

from eha_control.params.schema import (NODE_CUTOFF, NODES, PACKAGE_NODES, ROS_STANDARD, SCHEMA,
                                       SECTION_OF, ParamError, check, closest, defaults,
                                       node_local_spec)

__all__ = ['config_path', 'load_params', 'parse_override']

_PARAMS_KEY = 'ros__parameters'

#: libyaml when PyYAML has it (rcl's parser is libyaml too; ~10x faster than pure Python)
_BaseLoader: Any = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


class _DuplicateKeyError(yaml.MarkedYAMLError):
    """A mapping holds the same key twice (YAML forbids it; PyYAML keeps the last)."""


class _Loader(_BaseLoader):  # type: ignore[misc, valid-type]
    """SafeLoader that reads ``3.2e10`` as a float (YAML 1.2, as rcl's parser does) and
    refuses duplicate keys (PyYAML, like rcl, would silently keep the last)."""

    def get_single_node(self) -> Any:
        node = super().get_single_node()
        if node is not None:
            _check_unique(node)
        return node


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$''', re.X),
    list('-+0123456789.'),
)


def _check_unique(root: yaml.Node) -> None:
    """Raise ``_DuplicateKeyError`` for the first mapping key that occurs twice."""
    seen_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, '')]
    while stack:
        node, where = stack.pop()
        if id(node) in seen_nodes:  # an alias: checked where it was defined
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[Any, Any] = {}
            for key, value in node.value:
                label = key.value if isinstance(key, yaml.ScalarNode) else None
                if label is not None and key.tag != 'tag:yaml.org,2002:merge':
                    name = label if label != _PARAMS_KEY else ''
                    path = f'{where}.{name}' if where and name else (where or name)
                    ident = (key.tag, label)
                    if ident in first:
                        shown = f'{where}.{label}' if where else label
                        msg = (f'duplicate key {shown} (first at line '
                               f'{first[ident].start_mark.line + 1})')
                        raise _DuplicateKeyError(problem=msg, problem_mark=key.start_mark)
                    first[ident] = key
                else:
                    path = where
                stack.append((value, path))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, where) for item in node.value)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line for a YAML error: where (line, column) and what."""
    if isinstance(exc, _DuplicateKeyError):
        mark = exc.problem_mark
        return f'line {mark.line + 1}: {exc.problem}'
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        what = exc.problem or exc.context or 'syntax error'
        context = f' ({exc.context})' if exc.context and exc.problem else ''
        return f'not valid YAML{where}: {what}{context}'
    if isinstance(exc, yaml.reader.ReaderError):
        return (f'not valid YAML: character #x{exc.character:04x} at offset {exc.position}: '
                f'{exc.reason}')
    return 'not valid YAML: ' + ' '.join(str(exc).split())


def _read_yaml(path: Path, source: str) -> Any:
    """The YAML document of ``path``; ``ParamError`` (one line) if it is not one."""
    if path.is_dir():
        msg = f'{source}: is a directory, not a params file'
        raise ParamError(msg)
    try:
        data = path.read_bytes()
    except OSError as exc:
        msg = f'{source}: cannot read params file: {exc.strerror or exc}'
        raise ParamError(msg) from None
    if b'\0' in data:
        msg = (f'{source}: a binary file (NUL byte at offset {data.index(0)}), not a params '
               'YAML')
        raise ParamError(msg)
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError as exc:
        msg = (f'{source}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}),'
               ' not a params YAML')
        raise ParamError(msg) from None
    try:
        doc = yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader
    except yaml.YAMLError as exc:
        msg = f'{source}: {_yaml_problem(exc)}'
        raise ParamError(msg) from None
    except RecursionError:
        msg = f'{source}: not valid YAML: nested too deeply'
        raise ParamError(msg) from None
    if doc is None or doc == {}:
        msg = (f'{source}: empty params file (no node sections, nothing to configure); refused '
               'rather than run the defaults: leave --params out for the shipped design '
               '(config/eha.yaml)')
        raise ParamError(msg)
    if not isinstance(doc, dict):
        msg = (f'{source}: expected a mapping of node names to ros__parameters, got '
               f'{_kind(doc)}')
        raise ParamError(msg)
    return doc


def _kind(value: Any) -> str:
    return {list: 'a list', str: 'a string', int: 'a number', float: 'a number',
            bool: 'a boolean'}.get(type(value), type(value).__name__)


def _sections(doc: dict[Any, Any], source: str) -> list[tuple[str, dict[Any, Any]]]:
    """``(section key, its ros__parameters)`` in file order.

    A section is ``NAME: {ros__parameters: {...}}``; its key may carry a namespace
    (``/ns/eha_sim``), and namespaces may also nest as mappings (``ns: {eha_sim:
    {ros__parameters: ...}}``), as rcl allows; the nested form comes back as ``ns/eha_sim``."""
    out: list[tuple[str, dict[Any, Any]]] = []

    def walk(mapping: dict[Any, Any], prefix: str) -> None:
        for key, section in mapping.items():
            where = f'{prefix}{key}'
            if not isinstance(section, dict) or not section:
                msg = f'{source}: section {where} must contain a ros__parameters mapping'
                raise ParamError(msg)
            if _PARAMS_KEY in section:
                others = [k for k in section if k != _PARAMS_KEY]
                if others:
                    msg = (f'{source}: section {where}: {others[0]} is beside ros__parameters,'
                           ' not inside it (indent it under ros__parameters)')
                    raise ParamError(msg)
                values = section[_PARAMS_KEY]
                if values is None:
                    values = {}  # `ros__parameters:` with every value left out
                if not isinstance(values, dict):
                    msg = (f'{source}: section {where}: ros__parameters must be a mapping of '
                           f'parameter names to values, got {_kind(values)}')
                    raise ParamError(msg)
                out.append((where, values))
                continue
            typo = closest(_PARAMS_KEY, [k for k in section if isinstance(k, str)])
            if typo is not None or _node_name(where) in PACKAGE_NODES:
                msg = (f'{source}: section {where} has no ros__parameters mapping'
                       + (f' (found {typo}; did you mean ros__parameters?)' if typo else ''))
                raise ParamError(msg)
            walk(section, where + '/')  # a namespace level: ns: {node: {ros__parameters}}

    walk(doc, '')
    return out


def _node_name(key: str) -> str:
    """The node-name part of a section key: ``/ns/eha_sim`` -> ``eha_sim``, ``/**`` -> ``**``."""
    return key.rstrip('/').rsplit('/', 1)[-1]


def _foreign(key: str, name: str, source: str) -> str:
    near = closest(name, PACKAGE_NODES, NODE_CUTOFF)
    where = '' if key == name else f'section {key}: '
    return (f'{source}: {where}{name} is no node of eha_joint'
            + (f'; did you mean {near}?' if near else
               f' (its nodes: {", ".join(PACKAGE_NODES)})'))


def _split_sections(doc: Any, source: str, foreign: list[str] | None
                    ) -> tuple[list[tuple[str, tuple[str, ...], dict[Any, Any]]],
                               list[tuple[str, dict[Any, Any]]]]:
    """The file's sections: (shared ones with the nodes they apply to, each node's own); a
    section of no node of this package raises, or is appended to ``foreign``."""
    shared: list[tuple[str, tuple[str, ...], dict[Any, Any]]] = []
    per_node: list[tuple[str, dict[Any, Any]]] = []
    for key, values in _sections(doc, source):
        name = _node_name(key)
        if '*' in name:
            users = tuple(n for n in PACKAGE_NODES if fnmatchcase(n, name))
            if users:
                shared.append((key, users, values))
                continue
        elif name in PACKAGE_NODES:
            per_node.append((name, values))
            continue
        problem = _foreign(key, name, source)
        if foreign is None:
            raise ParamError(problem)
        foreign.append(problem)
    return shared, per_node


def _apply_shared(out: dict[str, dict[str, Any]], key: str, users: tuple[str, ...],
                  values: dict[Any, Any], source: str) -> None:
    """A shared (wildcard) section: each value checked against, and given to, every node
    whose schema has it (the driver: eha_sim's); the recorder checks its own parameters."""
    schemas = {n: SECTION_OF.get(n, n) for n in users if SECTION_OF.get(n, n) in SCHEMA}
    for name, value in values.items():
        if name in ROS_STANDARD:
            _check_standard(key, name, value, source)
            continue
        takers = [n for n, sec in schemas.items() if name in SCHEMA[sec]]
        if not takers and schemas:
            near = closest(name, {p for sec in schemas.values() for p in SCHEMA[sec]})
            msg = (f'{source}: unknown shared parameter {key}.{name}'
                   + (f' (did you mean {near}?)' if near else '')
                   + f'; a shared value must be a parameter of {", ".join(schemas)}')
            raise ParamError(msg)
        for node in takers:
            v = check(node, name, value, source)
            if node in out:
                out[node][name] = v


def load_params(path: str | Path | None, *, foreign: list[str] | None = None,
                node_local: bool = False) -> dict[str, dict[str, Any]]:
    """Load a ROS 2 params YAML into ``{node: {name: value}}`` over the defaults, validated.

    No file (``None``): the defaults, which are the shipped design (``config/eha.yaml``).
    Anything wrong raises ``ParamError`` with one line naming the file and the section, key or
    line: unreadable, a directory, binary, not UTF-8, not YAML, empty (refused rather than
    run the defaults without a word), not a mapping, a duplicate key, a bad value.

    Section keys (as rcl reads them): the last ``/``-separated part is the node name, the rest
    its namespace, which is not matched (one file may configure this package's nodes in any
    namespace; ``/ns/eha_sim`` and nested ``ns: {eha_sim: ...}`` are ``eha_sim``'s sections).
    A node name with a wildcard (``/**``, ``/ns/*``, ``eha_*``) is shared: its values apply to
    every matching node that declares them, and must be declared by one of them.  Sections
    apply in this order: shared ones, then the node's own (in file order, the later wins).
    ``eha_driver`` is checked against ``eha_sim``'s schema, ``eha_recorder`` (no schema section)
    against its node-local parameters alone.  A section for a node that is not one of this package's
    (``schema.PACKAGE_NODES``) is an error naming the closest node (``eha_controler is no node
    of eha_joint; did you mean eha_controller?``): ROS ignores such a section, so a typo
    would run the defaults unseen.  With ``foreign`` (a list: the nodes, whose params file
    may configure other packages' nodes too) those messages are appended to it instead.

    A node's own parameters (``eha_control.params.node_local``: ``command_timeout``,
    ``realtime_priority``, ...) are checked the same way but not returned (the nodes read
    them from the file), unless ``node_local`` is true: then those its own section sets are
    in its dict too (the device emulator reads the plant's safety limits this way).
    """
    out = defaults()
    if path is None:
        return out
    path = Path(path)
    source = str(path)
    doc = _read_yaml(path, source)
    shared, per_node = _split_sections(doc, source, foreign)
    for key, users, values in shared:
        _apply_shared(out, key, users, values, source)
    for node, values in per_node:  # each section checked whole; a later one wins
        schema = SCHEMA.get(SECTION_OF.get(node, node), {})  # eha_recorder: node-local only
        for name, value in values.items():
            if name in ROS_STANDARD:
                _check_standard(node, name, value, source)
            elif name in schema:
                v = check(node, name, value, source)
                if node in out:
                    out[node][name] = v
            else:
                v = check(node, name, value, source, node_local=True)
                if node_local and node in out:
                    out[node][name] = v
    return out


def _check_standard(where: str, name: str, value: Any, source: str) -> None:
    """``use_sim_time`` and ``start_type_description_service``: rclpy's own booleans."""
    if not isinstance(value, bool):
        msg = f'{source}: {where}.{name} = {value!r} has the wrong type: expected true or false'
        raise ParamError(msg)


def parse_override(text: str, params: dict[str, dict[str, Any]], *,
                   node_local: bool = False) -> None:
    """Apply ``NODE.PARAM=VALUE`` (value parsed by the parameter's type) to ``params``.

    ``node_local``: a node's own parameters (``eha_control.params.node_local``) are accepted too
    (``eha run``, which passes them to the node); ``eha sim`` has no nodes to pass them to."""
    source = f'--set {text}'
    if '=' not in text or '.' not in text.split('=', 1)[0]:
        msg = f'{source}: expected NODE.PARAM=VALUE, e.g. eha_controller.K1=100.0'
        raise ParamError(msg)
    key, raw = text.split('=', 1)
    node, name = key.split('.', 1)
    if node not in SCHEMA:
        near = closest(node, NODES, NODE_CUTOFF)
        msg = (f'{source}: {node} is no node this command configures; expected one of '
               f'{", ".join(NODES)}' + (f' (did you mean {near}?)' if near else ''))
        raise ParamError(msg)
    spec = SCHEMA[node].get(name)
    if spec is None and node_local:
        spec = node_local_spec(node, name)
    if spec is None:
        check(node, name, None, source, node_local=node_local)  # raises, naming the known
        raise AssertionError  # pragma: no cover
    value: Any
    try:
        if spec.type is bool:
            low = raw.strip().lower()
            if low not in ('true', 'false', '1', '0', 'on', 'off'):
                raise ValueError(raw)
            value = low in ('true', '1', 'on')
        elif spec.type is int:
            value = int(raw)
        elif spec.type is float:
            value = float(raw)
        else:
            value = raw
    except ValueError:
        msg = f'{source}: {node}.{name} = {raw!r} has the wrong type: expected {spec.range_text()}'
        raise ParamError(msg) from None
    params[node][name] = check(node, name, value, source, node_local=node_local)




def config_path(name: str) -> Path:
    """Path of a packaged config file (``eha.yaml``, ``paper.yaml``).

    Looks in the source tree (editable install) and then in the ament share directory
    (colcon install), so it works with ``pip install -e .`` and under ``ros2 run``.
    """
    here = Path(__file__).resolve().parents[2] / 'config' / name
    if here.is_file():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory('eha_joint')) / 'config' / name
        if share.is_file():
            return share
    except Exception:  # noqa: BLE001 - ament index absent or package not registered
        pass
    msg = f'config file {name!r} not found next to the sources or in share/eha_joint/config'
    raise ParamError(msg)
