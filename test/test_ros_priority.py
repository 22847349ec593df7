"""``realtime_priority``: the plant and controller nodes put every thread of their process
under SCHED_FIFO (the ros2_control_node ``thread_priority`` convention), warn and run on
when the OS refuses, and leave lockstep alone.  Real node processes; the scheduling policy
is read back from the kernel."""

from __future__ import annotations

import os
import shutil
import time

import pytest

from ros_util import PAPER, NodeProcess

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

from eha_control.params.node_local import REALTIME_PRIORITY  # noqa: E402
from eha_control.ros.runtime import apply_realtime_priority  # noqa: E402


def _policies(pid: int) -> dict[int, tuple[int, int]]:
    """{thread id: (policy, priority)} of every thread of ``pid``."""
    out = {}
    for t in os.listdir(f'/proc/{pid}/task'):
        try:
            out[int(t)] = (os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority)
        except OSError:
            pass
    return out


def _fifo(pols: dict[int, tuple[int, int]]) -> set[int]:
    return {t for t, (pol, _) in pols.items() if pol == os.SCHED_FIFO}


def _wait_log(proc: NodeProcess, text: str, timeout: float = 30.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out = proc.output()
        if text in out:
            return out
        if proc.proc.poll() is not None:
            break
        time.sleep(0.1)
    return proc.output()


def _can_fifo() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.parametrize('node', ['eha_sim', 'eha_controller'])
def test_priority_puts_every_thread_under_fifo(tmp_path, domain, node):
    args = ['--ros-args', '--params-file', str(PAPER), '-p', 'realtime_priority:=7']
    proc = NodeProcess(node, args, domain, tmp_path)
    try:
        out = _wait_log(proc, 'realtime_priority')
        pols = _policies(proc.pid)
    finally:
        code = proc.stop()
    assert code == 0, out[-2000:]
    if _can_fifo():
        assert 'threads under SCHED_FIFO 7' in out, out[-2000:]
        assert len(pols) > 3 and set(pols.values()) == {(os.SCHED_FIFO, 7)}, pols
    else:  # an unprivileged machine: the warning, normal scheduling
        assert 'SCHED_FIFO refused' in out and not _fifo(pols)


def test_refused_priority_warns_and_the_node_runs_normally(tmp_path, domain):
    capsh = shutil.which('capsh')
    if capsh is None or not _can_fifo():
        pytest.skip('needs capsh and the privilege to drop (CAP_SYS_NICE)')
    # the same node without CAP_SYS_NICE (and RLIMIT_RTPRIO 0): the kernel refuses
    import shlex
    import subprocess
    import sys

    from ros_util import ros_env

    log = tmp_path / 'sim.log'
    cmd = (f'ulimit -r 0; exec {shlex.quote(sys.executable)} -m eha_sim.ros.sim_node --ros-args '
           f'--params-file {shlex.quote(str(PAPER))} -p realtime_priority:=7')
    with log.open('wb') as f:
        p = subprocess.Popen([capsh, '--drop=cap_sys_nice', '--', '-c', cmd],
                             env=ros_env(domain), stdout=f, stderr=subprocess.STDOUT,
                             start_new_session=True)
    try:
        end = time.monotonic() + 30.0
        while time.monotonic() < end and 'realtime_priority' not in log.read_text():
            time.sleep(0.1)
        time.sleep(0.3)
        alive = p.poll() is None
        pols = _policies(p.pid) if alive else {}
    finally:
        p.send_signal(2)
        try:
            code = p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            code = p.wait(5)
    out = log.read_text()
    assert 'SCHED_FIFO refused' in out and 'running with normal scheduling' in out, out[-2000:]
    assert alive and pols and not _fifo(pols), pols
    assert code == 0, out[-2000:]


def test_lockstep_ignores_the_priority(tmp_path, domain):
    args = ['--ros-args', '--params-file', str(PAPER), '-p', 'use_sim_time:=true',
            '-p', 'realtime_priority:=7']
    proc = NodeProcess('eha_sim', args, domain, tmp_path)
    try:
        out = _wait_log(proc, 'lockstep at')
        time.sleep(0.5)
        pols = _policies(proc.pid)
    finally:
        code = proc.stop()
    assert code == 0, out[-2000:]
    assert pols and not _fifo(pols) and 'SCHED_FIFO' not in proc.output()


class _FakeNode:
    def __init__(self, prio: int, sim_time: bool = False) -> None:
        self.values = {REALTIME_PRIORITY.name: prio, 'use_sim_time': sim_time}

    def has_parameter(self, name: str) -> bool:
        return name in self.values

    def get_parameter(self, name: str):
        class _P:
            value = self.values[name]
        return _P()


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def warning(self, text: str) -> None:
        self.lines.append(('warning', text))

    def info(self, text: str) -> None:
        self.lines.append(('info', text))


def test_refusal_midway_restores_normal_scheduling(monkeypatch):
    """All or nothing: when one thread is refused, the ones already set go back."""
    calls: list[tuple[int, int]] = []
    first = {'done': False}

    def fake(tid: int, policy: int, _param) -> None:
        calls.append((tid, policy))
        if policy == os.SCHED_FIFO:
            if first['done']:
                raise PermissionError(1, 'Operation not permitted')
            first['done'] = True

    monkeypatch.setattr(os, 'sched_setscheduler', fake)
    log = _Log()
    assert apply_realtime_priority([_FakeNode(0), _FakeNode(9)], log) == 0
    assert [p for _, p in calls].count(os.SCHED_FIFO) == 2
    assert calls[-1][1] == os.SCHED_OTHER and log.lines[-1][0] == 'warning'
    assert 'realtime_priority 9' in log.lines[-1][1]
    calls.clear()
    assert apply_realtime_priority([_FakeNode(0)], log) == 0 and not calls
    assert apply_realtime_priority([_FakeNode(9, sim_time=True)], log) == 0 and not calls
