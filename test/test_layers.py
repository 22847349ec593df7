"""The layers of docs/ARCHITECTURE.md, checked on the code as written and as it runs.

* the table between ``<!-- layers:begin -->`` and ``<!-- layers:end -->`` in
  docs/ARCHITECTURE.md is the one definition of the layer order; every module is in exactly
  one layer, and every import (at module level or inside a function) goes to the module's own
  layer or a lower one;
* no module imports another in a cycle at module level;
* the ROS imports of each layer are what its row allows (``no`` / ``functions`` / ``yes``);
* in a fresh interpreter where rclpy (or every ROS package) cannot be imported, the layers
  that must do without it import, and ``eha sim``, ``eha check``, ``eha compare``,
  ``eha robust`` and ``eha report`` run.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import import_graph as ig

REPO = ig.REPO
ARCH = REPO / 'docs' / 'ARCHITECTURE.md'

#: imports that break the layer order today, each with its reason; the test fails when one
#: of them is gone (then delete it here) so the list cannot go stale
KNOWN_EXCEPTIONS: dict[tuple[str, str], str] = {
    ('eha_control.core.baselines', 'eha_control.params'):
        '`make_controller(params)` (inside a function) reads the schema; it belongs in params '
        'or analysis',
}


@dataclass(frozen=True)
class Layer:
    number: int
    name: str
    patterns: tuple[str, ...]
    rclpy: str  #: 'no' | 'functions' | 'yes'
    other_ros: str

    def holds(self, module: str) -> bool:
        for p in self.patterns:
            if p.endswith('.*'):
                base = p[:-2]
                if module == base or module.startswith(base + '.'):
                    return True
            elif module == p:
                return True
        return False


def layers() -> list[Layer]:
    text = ARCH.read_text(encoding='utf-8')
    block = text.split('<!-- layers:begin -->', 1)[1].split('<!-- layers:end -->', 1)[0]
    out = []
    for line in block.strip().splitlines()[2:]:  # (header and rule)
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        number, name, mods, rclpy, other = cells
        pats = tuple(m.strip().strip('`') for m in mods.split(','))
        assert rclpy in ('no', 'functions', 'yes') and other in ('no', 'functions', 'yes'), line
        out.append(Layer(int(number), name, pats, rclpy, other))
    assert [la.number for la in out] == list(range(1, len(out) + 1)), 'layers numbered 1..n'
    return out


def layer_of(module: str, table: list[Layer]) -> Layer:
    found = [la for la in table if la.holds(module)]
    assert len(found) == 1, (module, [la.name for la in found])
    return found[0]


def test_every_module_is_in_exactly_one_layer() -> None:
    table = layers()
    missing, twice = [], []
    for name in ig.modules():
        n = sum(la.holds(name) for la in table)
        (missing if n == 0 else twice if n > 1 else []).append(name)
    assert not missing, f'modules in no layer of docs/ARCHITECTURE.md: {missing}'
    assert not twice, f'modules in two layers: {twice}'
    for la in table:  # and every row names something
        for p in la.patterns:
            assert any(Layer(0, '', (p,), 'no', 'no').holds(m) for m in ig.modules()), (la, p)


def test_imports_go_down_the_layers() -> None:
    table = layers()
    mods = ig.modules()
    known = set(mods)
    bad, seen_exceptions = [], set()
    for name, m in mods.items():
        mine = layer_of(name, table)
        for imp in m.imports:
            if not ig.internal(imp.target):
                continue
            target = ig.owner(imp.target, known)
            assert target, (name, imp)
            theirs = layer_of(target, table)
            if theirs.number > mine.number:
                key = (name, target)
                if key in KNOWN_EXCEPTIONS:
                    seen_exceptions.add(key)
                    continue
                where = 'module level' if imp.module_level else 'in a function'
                bad.append(f'{m.path.relative_to(REPO)}:{imp.line} ({mine.number} {mine.name}) '
                           f'imports {target} ({theirs.number} {theirs.name}) {where}')
    assert not bad, 'imports up the layers:\n' + '\n'.join(bad)
    stale = set(KNOWN_EXCEPTIONS) - seen_exceptions
    assert not stale, f'no longer needed, remove from KNOWN_EXCEPTIONS: {stale}'


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def module_graph() -> dict[str, set[str]]:
    """Module-level imports between the package's modules (``TYPE_CHECKING`` left out)."""
    mods = ig.modules()
    known = set(mods)
    return {name: {ig.owner(i.target, known) for i in m.imports
                   if ig.internal(i.target) and i.module_level and not i.type_checking} - {name}
            for name, m in mods.items()}


def test_no_module_level_import_cycle() -> None:
    assert not _cycles(module_graph()), _cycles(module_graph())


def test_the_cycle_finder_finds_cycles() -> None:
    g = {'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}, 'e': {'e'} - {'e'}}
    assert _cycles(g) == [['a', 'b', 'c']]
    assert not _cycles({'a': {'b'}, 'b': set()})


def test_ros_imports_are_what_each_layer_allows() -> None:
    table = layers()
    bad = []
    for name, m in ig.modules().items():
        la = layer_of(name, table)
        for imp in m.imports:
            top = imp.target.split('.')[0]
            if not ig.is_ros(top) or imp.type_checking:
                continue
            rule = la.rclpy if top == 'rclpy' else la.other_ros
            if rule == 'no' or (rule == 'functions' and imp.module_level):
                bad.append(f'{m.path.relative_to(REPO)}:{imp.line} ({la.name}: {top} {rule}) '
                           f'imports {imp.target}'
                           f'{" at module level" if imp.module_level else ""}')
    assert not bad, '\n'.join(bad)


def test_every_module_is_on_the_architecture_map() -> None:
    text = ARCH.read_text(encoding='utf-8')
    missing = [str(m.path.relative_to(REPO)) for m in ig.modules().values()
               if f'`{m.path.relative_to(REPO)}`' not in text]
    assert not missing, f'docs/ARCHITECTURE.md does not list {missing}'


# -- the same, at run time: rclpy (or every ROS package) made unimportable ---------------

#: run in a fresh interpreter: ``python -c BLOCKER MODE ARGV...`` with MODE ``rclpy`` (only
#: rclpy unimportable) or ``ros`` (every ROS package), then ``eha ARGV`` or ``import ARGV``
BLOCKER = r'''
import importlib.abc, json, re, sys
mode, what, args = sys.argv[1], sys.argv[2], sys.argv[3:]
ros = re.compile(%r)
tried = []
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split('.')[0]
        if top == 'rclpy' or (mode == 'ros' and ros.match(top)):
            tried.append(name)
            raise ModuleNotFoundError(f'No module named {name!r} (blocked: {mode})', name=name)
        return None
sys.meta_path.insert(0, Block())
if what == 'import':
    import importlib
    for m in args:
        importlib.import_module(m)
    rc = 0
else:
    from eha_control.cli.main import main
    rc = main(args)
loaded = sorted(k for k in sys.modules if ros.match(k.split('.')[0])
                and (mode == 'ros' or k.split('.')[0] == 'rclpy'))
print(json.dumps({'tried': tried, 'loaded': loaded}), file=sys.stderr)
sys.exit(rc)
''' % ig._ROS_NAME.pattern  # noqa: SLF001


def blocked(mode: str, what: str, *args: str, cwd: Path = REPO,
            timeout: float = 120) -> tuple[subprocess.CompletedProcess[str], dict]:
    import tempfile

    home = tempfile.mkdtemp(prefix='eha_blocked_home_')  # (matplotlib's cache goes there)
    env = {'PYTHONPATH': str(REPO), 'PATH': '/usr/bin:/bin', 'HOME': home, 'MPLBACKEND': 'Agg'}
    proc = subprocess.run([sys.executable, '-c', BLOCKER, mode, what, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)
    last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else '{}'
    try:
        info = json.loads(last)
    except ValueError:
        info = {}
    return proc, info


def test_the_blocker_blocks() -> None:
    proc, info = blocked('rclpy', 'import', 'rclpy')
    assert proc.returncode != 0 and 'blocked: rclpy' in proc.stderr
    proc, _ = blocked('ros', 'import', 'sensor_msgs.msg')
    assert proc.returncode != 0 and 'blocked: ros' in proc.stderr
    proc, info = blocked('rclpy', 'import', 'sensor_msgs.msg')  # (not rclpy)
    assert proc.returncode == 0, proc.stderr


def needs(module: str) -> set[str]:
    """What importing ``module`` needs from ROS, by the table and the module-level graph:
    ``{'rclpy', 'other'}`` or a part of it (from the layers of everything it imports)."""
    table, graph = layers(), module_graph()
    seen, todo, out = set(), [module], set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        la = layer_of(m, table)
        out |= {'rclpy'} if la.rclpy == 'yes' else set()
        out |= {'other'} if la.other_ros == 'yes' else set()
        todo += graph[m]
    return out


def test_modules_that_need_no_ros_import_with_no_ros_package_at_all() -> None:
    """Every module whose layer, and the layers of all it imports at module level, say
    ``no``/``functions`` (msgs-pure, core, params, plant, device, bag, analysis, most of cli)
    imports with every ROS package unimportable."""
    names = sorted(n for n in ig.modules() if not needs(n))
    assert {'eha_control.core.model', 'eha_control.analysis.report', 'eha_sim.plant',
            'eha_sim.device.emulator', 'eha_control.bag.run_data', 'eha_msgs_py.cdr',
            'eha_control.cli.main', 'eha_control.cli.sim', 'eha_control.cli.check',
            'eha_control.cli.compare', 'eha_control.cli.robust',
            'eha_control.cli.report'} <= set(names)
    proc, info = blocked('ros', 'import', *names)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert info == {'tried': [], 'loaded': []}, info


def test_modules_that_need_only_messages_import_without_rclpy() -> None:
    """The contract, and what imports it at module level (``eha_control.cli.ros_doc``),
    import with rclpy unimportable."""
    names = sorted(n for n in ig.modules() if 'rclpy' not in needs(n))
    assert {'eha_msgs_py.contract', 'eha_control.cli.ros_doc'} <= set(names)
    proc, info = blocked('rclpy', 'import', *names)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert info == {'tried': [], 'loaded': []}, info


@pytest.mark.parametrize('argv', [
    ('sim', '--duration', '0.3', '--json'),
    ('check', 'config/eha.yaml', '--points', '2', '--json'),
    ('compare', '--cases', '1', '--seeds', '1', '--duration', '0.2', '--no-plot', '--json'),
    ('robust', '--n', '4', '--duration', '0.2', '--json'),
], ids=lambda a: a[0])
def test_offline_commands_run_with_no_ros_package(argv: tuple[str, ...]) -> None:
    proc, info = blocked('ros', 'eha', *argv)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert info == {'tried': [], 'loaded': []}, info
    json.loads(proc.stdout)  # (each printed its one JSON object)


@pytest.mark.slow
def test_report_and_bag_run_without_rclpy(lockstep_bag: Path, tmp_path: Path) -> None:
    """``eha report`` (and ``eha bag info``) decode with rosbags: it needs the message packages (the contract names
    the topics) but not rclpy."""
    pytest.importorskip('rosbags')
    proc, info = blocked('rclpy', 'eha', 'report', str(lockstep_bag), '--out',
                         str(tmp_path / 'out'), '--json')
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert info == {'tried': [], 'loaded': []}, info
    m = json.loads(proc.stdout)
    info_proc, info = blocked('rclpy', 'eha', 'bag', 'info', str(lockstep_bag))
    assert info_proc.returncode == 0 and info == {'tried': [], 'loaded': []}, info_proc.stderr
    assert m['samples_used'] == 601 and m['stable'] and re.match('lockstep', m['mode'])
    assert (tmp_path / 'out' / 'metrics.json').is_file()
