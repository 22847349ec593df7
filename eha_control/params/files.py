"""Params files: ROS 2 params YAML into validated ``{node: {name: value}}``, and ``--set``.

One params file configures every node: ``eha_sim:``, ``eha_controller:``, ``eha_reference:``
sections with ``ros__parameters:``, shared values under ``/**:``; every value is checked
against ``eha_control.params.schema``.  Pure Python: no rclpy import.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from eha_control.params.schema import (NODES, ROS_STANDARD, SCHEMA, ParamError, check, defaults,
                                       node_local_spec)

__all__ = ['config_path', 'load_params', 'parse_override']


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``3.2e10`` as a float (YAML 1.2, as rcl's parser does)."""


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$''', re.X),
    list('-+0123456789.'),
)



def load_params(path: str | Path | None) -> dict[str, dict[str, Any]]:
    """Load a ROS 2 params YAML into ``{node: {name: value}}`` over the defaults, validated.

    ``/**`` values apply to every node that declares them; a node's own section wins.
    Sections for nodes this package does not know (e.g. a hardware driver's) are ignored.
    A node's own parameters (``eha_control.params.node_local``: ``command_timeout``,
    ``realtime_priority``, ...) are checked the same way but not returned: the nodes read
    them from the file.
    """
    out = defaults()
    if path is None:
        return out
    path = Path(path)
    source = str(path)
    try:
        doc = yaml.load(path.read_text(encoding='utf-8'), Loader=_Loader)  # noqa: S506
    except OSError as exc:
        msg = f'{source}: cannot read params file: {exc.strerror}'
        raise ParamError(msg) from exc
    except yaml.YAMLError as exc:
        msg = f'{source}: not valid YAML: {exc}'
        raise ParamError(msg) from exc
    if doc is None:
        return out
    if not isinstance(doc, dict):
        msg = f'{source}: expected a mapping of node names to ros__parameters'
        raise ParamError(msg)
    shared: dict[str, Any] = {}
    per_node: dict[str, dict[str, Any]] = {}
    for key, section in doc.items():
        if not isinstance(section, dict) or not isinstance(section.get('ros__parameters'), dict):
            msg = f'{source}: section {key!r} must contain a ros__parameters mapping'
            raise ParamError(msg)
        values = section['ros__parameters']
        name = str(key).lstrip('/')
        if name == '**':
            shared.update(values)
        elif name in SCHEMA:
            per_node[name] = values
    for name, value in shared.items():
        users = [n for n in NODES if name in SCHEMA[n]]
        if not users:
            msg = f'{source}: unknown shared parameter /**.{name}'
            raise ParamError(msg)
        for node in users:
            out[node][name] = check(node, name, value, source)
    for node, values in per_node.items():
        for name, value in values.items():
            if name in SCHEMA[node] or name in ROS_STANDARD:
                if name in SCHEMA[node]:
                    out[node][name] = check(node, name, value, source)
            else:
                check(node, name, value, source, node_local=True)
    return out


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
    spec = SCHEMA.get(node, {}).get(name)
    if spec is None and node_local and node in SCHEMA:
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
