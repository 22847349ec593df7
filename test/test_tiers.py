"""The test tiers themselves: the markers are where they belong, and under ``make test`` a
skip for a missing import fails instead of passing."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

#: what makes a test start rclpy or node processes: a fixture, a helper, a node module
ROS_FIXTURES = {'domain', 'procs'}
ROS_NAMES = {'Listener', 'NodeProcess', 'start_nodes', 'start_recorder', 'start_publisher',
             'Proc', 'eha_run_cmd', 'run_with_probe', 'Responder', 'Baseline'}
#: tests that name those but start no process, and why
NOT_ROS = {
    'test_eha_run_refuses_the_values_it_sets_itself': 'eha run exits 2 on its arguments, '
                                                      'before it starts anything',
    'test_process_specs_for_the_emulator': 'builds the command lines only',
}


def _marks(decorators: list[ast.expr]) -> set[str]:
    out = set()
    for d in decorators:
        node = d.func if isinstance(d, ast.Call) else d
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute) and \
                node.value.attr == 'mark':
            out.add(node.attr)
    return out


def _module_marks(tree: ast.Module) -> set[str]:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == 'pytestmark'
                                                for t in node.targets):
            vals = node.value.elts if isinstance(node.value, ast.List) else [node.value]
            return {v.attr for v in vals if isinstance(v, ast.Attribute)}
    return set()


def _starts_ros(fn: ast.FunctionDef) -> bool:
    if ROS_FIXTURES & {a.arg for a in fn.args.args}:
        return True
    for node in ast.walk(fn):
        if isinstance(node, ast.Name) and node.id in ROS_NAMES:
            return True
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and (
                node.value.startswith(('eha_control.ros.', 'eha_sim.ros.'))):
            return True
        if isinstance(node, ast.List):  # [python, -m, eha_control.cli.main, run, ...]
            words = [e.value for e in node.elts if isinstance(e, ast.Constant)]
            if 'eha_control.cli.main' in words and ('run' in words or 'bench' in words):
                return True
    return False


def test_every_test_that_starts_ros_is_marked_ros() -> None:
    unmarked, seen = [], set()
    for path in sorted(HERE.glob('test_*.py')):
        tree = ast.parse(path.read_text(encoding='utf-8'))
        module = _module_marks(tree)
        for fn in tree.body:
            if not isinstance(fn, ast.FunctionDef) or not fn.name.startswith('test_'):
                continue
            if not _starts_ros(fn):
                continue
            if fn.name in NOT_ROS:
                seen.add(fn.name)
                continue
            if 'ros' not in module | _marks(fn.decorator_list):
                unmarked.append(f'{path.name}::{fn.name}')
    assert not unmarked, f'start ROS but are not marked ros: {unmarked}'
    assert seen == set(NOT_ROS), f'stale NOT_ROS entries: {set(NOT_ROS) - seen}'


def test_ros_tests_that_judge_timing_are_marked_realtime() -> None:
    for name in ('test_ros_realtime.py', 'test_ros_stall.py', 'test_safety_watchdog.py',
                 'test_bench.py'):
        assert 'realtime' in _module_marks(ast.parse((HERE / name).read_text())), name


def _run_pytest(tmp: Path, **env: str) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if k not in ('EHA_REQUIRE_ROS', 'EHA_RERUN_ROS')}
    e.update(env)
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '-c', str(tmp / 'pytest.ini'), str(tmp)], cwd=tmp, env=e,
                          capture_output=True, text=True, timeout=120, check=False)


def test_make_test_fails_on_a_skip_for_a_missing_import(tmp_path: Path) -> None:
    shutil.copy(HERE / 'conftest.py', tmp_path / 'conftest.py')
    (tmp_path / 'pytest.ini').write_text('[pytest]\naddopts = -rs\n')
    (tmp_path / 'test_mod.py').write_text(
        'import pytest\npytest.importorskip("eha_no_such_module")\n\n'
        'def test_a():\n    pass\n')
    (tmp_path / 'test_fn.py').write_text(
        'import pytest\n\ndef test_b():\n    pytest.importorskip("eha_no_such_module")\n\n'
        'def test_c():\n    pytest.skip("a skip that is not an import")\n')
    plain = _run_pytest(tmp_path)
    assert plain.returncode == 0 and '3 skipped' in plain.stdout, plain.stdout
    strict = _run_pytest(tmp_path, EHA_REQUIRE_ROS='1')
    assert strict.returncode != 0, strict.stdout
    assert 'EHA_REQUIRE_ROS=1 (make test): this skip is a failure' in strict.stdout
    assert "could not import 'eha_no_such_module'" in strict.stdout
    (tmp_path / 'test_mod.py').unlink()  # (the one inside a test fails too)
    fn = _run_pytest(tmp_path, EHA_REQUIRE_ROS='1')
    assert fn.returncode == 1 and '1 failed' in fn.stdout and '1 skipped' in fn.stdout, fn.stdout


def test_make_test_reruns_a_failed_ros_test_twice_and_a_pure_one_never(tmp_path: Path) -> None:
    shutil.copy(HERE / 'conftest.py', tmp_path / 'conftest.py')
    (tmp_path / 'pytest.ini').write_text('[pytest]\nmarkers =\n    ros: r\n    realtime: t\n')
    # each test fails on its first call and passes on its second (a file counts the calls)
    (tmp_path / 'test_once.py').write_text(
        'import pytest\nfrom pathlib import Path\n\n'
        'def _second(name):\n'
        '    f = Path(__file__).with_name(name)\n'
        '    n = int(f.read_text()) if f.exists() else 0\n'
        '    f.write_text(str(n + 1))\n'
        '    assert n >= 1, "first call"\n\n'
        '@pytest.mark.ros\ndef test_ros():\n    _second("ros.n")\n\n'
        '@pytest.mark.realtime\ndef test_rt():\n    _second("rt.n")\n\n'
        'def test_pure():\n    _second("pure.n")\n\n'
        '@pytest.mark.ros\ndef test_ros_always_fails():\n    assert False\n')
    r = _run_pytest(tmp_path, EHA_RERUN_ROS='1', EHA_RERUN_DELAY='0')
    # the two marked ones pass on their re-run; the pure one fails (never re-run); one that
    # fails twice fails
    assert r.returncode == 1, r.stdout
    assert '2 failed, 2 passed, 4 rerun' in r.stdout, r.stdout  # (the last: twice)
    # why each failed the first time, though two passed later
    section = r.stdout.split('4 re-run: the failure before each', 1)[1]
    section = section.split('short test summary info', 1)[0]
    assert section.count('AssertionError: first call') == 2, r.stdout
    assert 'test_once.py::test_ros_always_fails:' in section, r.stdout
    assert (tmp_path / 'pure.n').read_text() == '1' and (tmp_path / 'ros.n').read_text() == '2'
    for f in ('ros.n', 'rt.n', 'pure.n'):
        (tmp_path / f).unlink()
    plain = _run_pytest(tmp_path)  # without it: nothing re-run
    assert '4 failed' in plain.stdout and 'rerun' not in plain.stdout, plain.stdout


def test_make_test_sets_the_requirement() -> None:
    text = (REPO / 'Makefile').read_text()
    test_rule = text.split('\ntest: ', 1)[1].split('\n\n', 1)[0]
    runs = [ln.strip() for ln in test_rule.splitlines() if '-m pytest' in ln]
    # two runs that together hold every test: the untimed ones on both cores, then the
    # realtime ones one at a time; each under the requirement, re-running a failed ROS test
    assert len(runs) == 2, runs
    assert all(r.startswith('EHA_REQUIRE_ROS=1 EHA_RERUN_ROS=1 ') for r in runs), runs
    assert "-n 3 --dist worksteal -m 'not realtime' test" in runs[0], runs
    assert runs[1].endswith("-m 'realtime' test") and '-n ' not in runs[1], runs
    unit = text.split('\ntest-unit: ', 1)[1].split('\n\n', 1)[0]
    assert "-m 'not ros and not slow and not realtime'" in unit and '-n 2' in unit
    ci = (REPO / '.ci' / 'run').read_text()
    assert 'exec make test ' in ci  # (CI runs make test: the same command as the README)
