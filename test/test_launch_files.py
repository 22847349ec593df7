"""The launch files (``launch/*.launch.xml``) against the package, without ``ros2 launch``.

This machine has no ``launch``/``launch_ros``, so each file is parsed (xml.etree) and its
substitutions are evaluated here, the few kinds the files use (``$(var)``, ``$(dirname)``,
``$(find-pkg-share eha_joint)``, ``$(equals)``, ``$(eval)``; any other kind fails the test, so
that what ships stays checkable).  Then, for every combination of the arguments that choose
what runs (plant sim|driver, record true|false, use_sim_time):

* every ``exec`` is a console script of setup.py whose module has a ``main``;
* every node name is a node of the params schema (``eha_control.params.PACKAGE_NODES``), and
  no name is started twice;
* every ``<param from=...>`` is a file of config/ (directly or through an argument's default);
* every ``<param name=... value=...>`` is a parameter of that node (the shared schema, its
  node-local ones in ``eha_control.params.node_local``, the standard ROS ones, or, for the
  recorder, the ones ``eha_recorder`` declares) and its value, typed as launch types it,
  passes the schema's check;
* every ``$(var x)`` is declared, every argument an ``<include>`` passes is declared by the
  included file, and the included file exists;

and setup.py installs the files to ``share/eha_joint/launch`` (test_colcon.py checks the
installed tree).
"""

from __future__ import annotations

import ast
import itertools
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

from eha_control import params as P
from eha_control.params.node_local import NODE_LOCAL
from eha_control.params.schema import PACKAGE_NODES, ROS_STANDARD, SECTION_OF

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / 'launch'
FILES = ('eha.launch.xml', 'plant.launch.xml', 'control.launch.xml')
PKG = 'eha_joint'
#: the console script of each kind of node (its parameters are that node's)
KIND_OF_EXEC = {'eha_sim_node': 'eha_sim', 'eha_driver_node': 'eha_driver',
                'eha_controller_node': 'eha_controller', 'eha_reference_node': 'eha_reference',
                'eha_recorder_node': 'eha_recorder'}


def _console_scripts() -> dict[str, str]:
    """setup.py's console scripts: name -> 'module:function'."""
    tree = ast.parse((REPO / 'setup.py').read_text(encoding='utf-8'))
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            eps = ast.literal_eval(node.value)
            return dict(e.replace(' ', '').split('=', 1) for e in eps['console_scripts'])
    raise AssertionError('setup.py has no entry_points')


def _node_params(kind: str) -> set[str]:
    if kind == 'eha_recorder':  # all node-local (RECORDER_EXTRAS): no section of the schema
        return set(NODE_LOCAL[kind]) | set(ROS_STANDARD)
    return (set(P.SCHEMA[SECTION_OF.get(kind, kind)]) | set(NODE_LOCAL.get(kind, {}))
            | set(ROS_STANDARD))


# -- a small evaluator of the substitutions the files use -----------------------------------

_INNER = re.compile(r'\$\(([a-z-]+)((?:[^()$]|\((?:[^()$])*\))*)\)')


def substitute(text: str, scope: dict[str, str], here: Path) -> str:
    """``text`` with every substitution evaluated (innermost first)."""
    while True:
        m = _INNER.search(text)
        if m is None:
            return text
        kind, arg = m.group(1), m.group(2).strip()
        if kind == 'var':
            assert arg in scope, f'$(var {arg}) is not declared (have {sorted(scope)})'
            value = scope[arg]
        elif kind == 'dirname':
            value = str(here)
        elif kind == 'find-pkg-share':
            assert arg == PKG, f'$(find-pkg-share {arg}): not this package'
            value = str(REPO)  # share/eha_joint holds config/ and launch/ as the tree does
        elif kind == 'equals':
            a, b = arg.split()
            value = 'true' if a == b else 'false'
        elif kind == 'eval':
            assert arg[0] == arg[-1] == "'", f'$(eval {arg}): expected one quoted expression'
            expr = arg[1:-1].replace("\\'", "'")
            value = str(eval(expr, {'__builtins__': {}}))  # noqa: S307 - our own files
        else:
            raise AssertionError(f'substitution $({kind} ...) is not one this test evaluates')
        text = text[:m.start()] + value + text[m.end():]


def condition(el: ET.Element, scope: dict[str, str], here: Path) -> bool:
    for attr, want in (('if', True), ('unless', False)):
        if attr in el.attrib:
            v = substitute(el.attrib[attr], scope, here).strip().lower()
            assert v in ('true', 'false', '1', '0'), f'{attr}="{el.attrib[attr]}" -> {v!r}'
            if (v in ('true', '1')) != want:
                return False
    return True


def typed(text: str) -> Any:
    """A ``<param value=...>`` as launch_ros types it (YAML rules; '' stays a string)."""
    return '' if text == '' else yaml.safe_load(text)


@dataclass
class Node:
    exec: str
    name: str
    file: str
    params: dict[str, Any] = field(default_factory=dict)
    param_files: list[Path] = field(default_factory=list)


def _args(root: ET.Element, given: dict[str, str], path: Path) -> dict[str, str]:
    scope: dict[str, str] = {}
    declared = {a.attrib['name'] for a in root.findall('arg')}
    for name in given:
        assert name in declared, f'{path.name}: an include passes {name!r}, not declared here'
    for a in root.findall('arg'):
        name = a.attrib['name']
        assert 'description' in a.attrib, f'{path.name}: arg {name} has no description'
        if name in given:
            scope[name] = given[name]
        else:
            assert 'default' in a.attrib, f'{path.name}: arg {name} has no default'
            scope[name] = substitute(a.attrib['default'], scope, path.parent)
    return scope


def launch(path: Path, given: dict[str, str] | None = None) -> list[Node]:
    """The nodes ``ros2 launch`` would start from ``path`` with the arguments ``given``."""
    root = ET.parse(path).getroot()
    assert root.tag == 'launch', path
    scope = _args(root, given or {}, path)
    nodes: list[Node] = []
    for el in root:
        if el.tag == 'arg' or not condition(el, scope, path.parent):
            continue
        if el.tag == 'include':
            inc = Path(substitute(el.attrib['file'], scope, path.parent))
            assert inc.is_file(), f'{path.name}: include {inc} does not exist'
            passed = {a.attrib['name']: substitute(a.attrib['value'], scope, path.parent)
                      for a in el.findall('arg')}
            nodes += launch(inc, passed)
        elif el.tag == 'node':
            assert el.attrib.get('pkg') == PKG, (path.name, el.attrib)
            n = Node(el.attrib['exec'], el.attrib['name'], path.name)
            for p in el.findall('param'):
                if 'from' in p.attrib:
                    n.param_files.append(Path(substitute(p.attrib['from'], scope, path.parent)))
                else:
                    n.params[p.attrib['name']] = typed(substitute(p.attrib['value'], scope,
                                                                  path.parent))
            nodes.append(n)
        else:
            raise AssertionError(f'{path.name}: <{el.tag}> is not checked by this test')
    return nodes


# -- the checks --------------------------------------------------------------------------------

CHOICES = {'plant': ('sim', 'driver'), 'record': ('true', 'false'),
           'use_sim_time': ('false', 'true')}


def _combinations(path: Path) -> list[dict[str, str]]:
    declared = {a.attrib['name'] for a in ET.parse(path).getroot().findall('arg')}
    keys = [k for k in CHOICES if k in declared]
    out = []
    for values in itertools.product(*(CHOICES[k] for k in keys)):
        given = dict(zip(keys, values))
        if given.get('plant') == 'driver' and given.get('use_sim_time') == 'true':
            continue  # a real actuator runs in real time only
        out.append(given)
    return out


@pytest.mark.parametrize('name', FILES)
def test_every_node_param_and_file_is_the_packages(name):
    path = LAUNCH / name
    scripts = _console_scripts()
    for given in _combinations(path):
        nodes = launch(path, given)
        assert nodes, (name, given)
        names = [n.name for n in nodes]
        assert len(names) == len(set(names)), f'{name} {given}: a node name twice: {names}'
        for n in nodes:
            where = f'{n.file} ({given}): {n.name}'
            assert n.exec in scripts, f'{where}: exec {n.exec} is no console script of setup.py'
            module, func = scripts[n.exec].split(':')
            src = REPO / (module.replace('.', '/') + '.py')
            assert f'def {func}(' in src.read_text(encoding='utf-8'), (where, module, func)
            assert n.name in PACKAGE_NODES, f'{where}: not a node of the params schema'
            kind = KIND_OF_EXEC[n.exec]
            if kind == 'eha_driver':  # the driver is a plant node: it reads eha_sim's section
                assert n.name == 'eha_sim', where
            else:
                assert n.name == kind, where
            for f in n.param_files:
                assert f.parent == REPO / 'config' and f.is_file(), (where, f)
                P.load_params(f)  # a valid params file of this package
            known = _node_params(kind)
            for pname, value in n.params.items():
                assert pname in known, f'{where}: {pname} is not a parameter of {kind}'
                if pname not in ROS_STANDARD:
                    P.check(kind, pname, value, where, node_local=True)
                elif pname == 'use_sim_time':
                    assert isinstance(value, bool), (where, value)


def test_each_file_starts_what_it_says():
    """eha = plant + control; the sim or the driver; the recorder only with record:=true;
    with the recorder the sim waits for its ground-truth subscription and every writer of
    the loop for the recorder's readers."""
    def run(name: str, **given: str) -> dict[str, Node]:
        return {n.name: n for n in launch(LAUNCH / name, given)}

    both = run('eha.launch.xml')
    assert {n: both[n].exec for n in both} == {
        'eha_sim': 'eha_sim_node', 'eha_controller': 'eha_controller_node',
        'eha_reference': 'eha_reference_node', 'eha_recorder': 'eha_recorder_node'}
    assert both['eha_sim'].params['wait_for_subscribers'] == 1
    assert both['eha_controller'].params['wait_for_subscribers'] == 1
    bare = run('eha.launch.xml', record='false', plant='driver')
    assert sorted(bare) == ['eha_controller', 'eha_reference', 'eha_sim']
    assert bare['eha_sim'].exec == 'eha_driver_node'
    assert bare['eha_sim'].params['wait_for_subscribers'] == 0
    assert 'use_sim_time' not in bare['eha_sim'].params
    # the start-up handshake, as eha run starts the nodes: each writer of the loop waits for
    # its loop readers and, with the recorder, the recorder's (test_ros_startup)
    loop = ('eha_sim', 'eha_controller', 'eha_reference')
    assert [both[n].params['wait_for_readers'] for n in loop] == [1, 1, 1]
    assert [bare[n].params['wait_for_readers'] for n in loop] == [0, 0, 0]
    assert run('plant.launch.xml')['eha_sim'].params['wait_for_readers'] == 0
    assert run('plant.launch.xml', wait_for_readers='1')['eha_sim'].params['wait_for_readers'] == 1
    ctl = run('control.launch.xml', record='false')
    assert [ctl[n].params['wait_for_readers'] for n in loop[1:]] == [0, 0]
    assert sorted(run('plant.launch.xml')) == ['eha_sim']
    assert sorted(run('control.launch.xml')) == ['eha_controller', 'eha_recorder',
                                                 'eha_reference']
    assert run('control.launch.xml', bag='runs/b')['eha_recorder'].params['output_dir'] == 'runs/b'
    assert run('plant.launch.xml', duration='5.0')['eha_sim'].params['duration'] == 5.0
    lock = run('eha.launch.xml', use_sim_time='true')
    assert all(lock[n].params['use_sim_time'] is True for n in ('eha_sim', 'eha_controller',
                                                                 'eha_reference'))
    assert lock['eha_recorder'].params['use_sim_time'] is False  # log times: system clock


def test_setup_py_installs_the_launch_files():
    text = (REPO / 'setup.py').read_text(encoding='utf-8')
    assert "(f'share/{package_name}/launch', sorted(glob('launch/*.launch.xml')))" in text
    assert sorted(p.name for p in LAUNCH.glob('*.launch.xml')) == sorted(FILES)


def test_the_evaluator_refuses_what_it_does_not_know(tmp_path):
    bad = tmp_path / 'x.launch.xml'
    bad.write_text('<launch><arg name="a" default="$(env HOME)" description="d"/></launch>')
    with pytest.raises(AssertionError, match='not one this test evaluates'):
        launch(bad)
    bad.write_text('<launch><node pkg="eha_joint" exec="eha_sim_node" name="eha_sim">'
                   '<param name="x" value="$(var nope)"/></node></launch>')
    with pytest.raises(AssertionError, match='not declared'):
        launch(bad)
