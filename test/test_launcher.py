"""``eha run``'s warm fork launcher (``eha_control.cli.launcher``): a forked node is a process
of its own, as exec would start it (session, parent-death signal, fds, signal handlers,
``sys.argv``), its exit code and log are its own, signals reach it as they would, and the
launcher falls back to exec when asked or when forking is unsafe.

Each scenario runs in a process of its own (test/launcher_probe.py): the launcher must be
the one that imports rclpy, which a pytest process may have done already."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ros_util import REPO, ros_env

PROBE = Path(__file__).resolve().parent / 'launcher_probe.py'


def _probe(scenario: str, log_dir: Path, env: dict[str, str] | None = None) -> dict[str, Any]:
    p = subprocess.run([sys.executable, str(PROBE), scenario, str(log_dir)], cwd=REPO,
                       env=env, capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope='module')
def contract(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    pytest.importorskip('rclpy')
    return _probe('contract', tmp_path_factory.mktemp('launcher'))


def test_children_are_forked_from_the_warm_interpreter(contract: dict[str, Any]) -> None:
    assert contract['mode'] == 'fork', contract['fallback']
    assert all(contract['forked'].values()), contract['forked']


def test_forked_child_is_set_up_as_exec_would(contract: dict[str, Any]) -> None:
    info = json.loads(contract['logs']['report'].splitlines()[0])
    assert info['argv'][1:] == ['--params', str(REPO / 'config' / 'eha.yaml'), 'report', '3']
    assert info['argv'][0].endswith('launcher_child.py')
    assert info['sid'] == info['pid'] == info['pgid']  # its own session
    assert info['pdeathsig'] == signal.SIGTERM  # dies with eha run
    assert info['handlers'] == {'SIGINT': 'default_int_handler', 'SIGTERM': 'SIG_DFL',
                                'SIGHUP': 'SIG_DFL', 'SIGPIPE': 'SIG_IGN'}
    assert info['blocked'] == []
    assert info['fds'] == [0, 1, 2, 3], info['fds']  # (3: the listing itself)
    assert info['python_threads'] == 1 and info['rclpy_imported']
    assert contract['report_args'] == info['argv']


def test_forked_child_exit_codes_and_logs(contract: dict[str, Any]) -> None:
    codes, logs = contract['codes'], contract['logs']
    assert codes['report'] == 3
    assert 'to stderr' in logs['report']  # stdout and stderr both in the log
    assert codes['raise'] == 1
    assert 'Traceback' in logs['raise'] and 'failed on purpose' in logs['raise']
    assert codes['sysexit'] == 1 and logs['sysexit'].strip().endswith('bad thing')


def test_signals_reach_the_child_and_poll_sees_them(contract: dict[str, Any]) -> None:
    assert contract['killed_started'] and contract['interrupted_started']
    assert contract['killed_poll_running'] is None
    assert contract['codes']['killed'] == -signal.SIGKILL
    # an uncaught KeyboardInterrupt ends it by SIGINT, as with python -m
    assert contract['codes']['interrupted'] == -signal.SIGINT
    assert 'KeyboardInterrupt' in contract['logs']['interrupted']


@pytest.mark.ros
def test_forked_nodes_stop_cleanly_and_fail_clearly(tmp_path: Path, domain: int) -> None:
    out = _probe('nodes', tmp_path, ros_env(domain))
    assert out['mode'] == 'fork' and out['forked'], out['fallback']
    assert out['started'], out['sigint_log']
    assert out['sigint_code'] == 0 and out['sigint_s'] < 5.0, out['sigint_log']
    assert 'Traceback' not in out['sigint_log'] and 'FATAL' not in out['sigint_log']
    assert out['killed_started'] and out['sigkill_code'] == -signal.SIGKILL
    assert out['bad_code'] == 2, out['bad_log']
    assert 'safe_current' in out['bad_log'] and 'Traceback' not in out['bad_log']


def test_exec_when_asked_or_when_fork_is_unsafe(tmp_path: Path) -> None:
    pytest.importorskip('rclpy')
    out = _probe('fallback', tmp_path)
    asked, auto = out['asked'], out['auto']
    assert asked['mode'] == 'exec' and asked['fallback'] is None and not asked['forked']
    assert asked['code'] == 4 and json.loads(asked['log'].splitlines()[0])['argv'][3] == 'report'
    assert auto['mode'] == 'exec' and 'thread' in auto['fallback'] and not auto['forked']
    assert auto['code'] == 5
