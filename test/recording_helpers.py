"""Shared by test_recorder.py, test_bag.py and bench_recorder.py: real recorder and
publisher processes on a private ROS domain and namespace, always ended by the caller."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent

#: this suite's ROS domain range (other suites here use 10-29)
DOMAIN_RANGE = range(30, 50)


#: the lock of the domain this process claimed last (one test at a time per process)
_claimed: list[Any] = []


def free_domain() -> int:
    """A domain of ``DOMAIN_RANGE`` whose DDS ports nobody has bound (an ``eha run`` without
    ROS_DOMAIN_ID picks any free domain, so a fixed one can collide with someone's run),
    claimed with a lock file as conftest's ``domain`` is (``test/domains.py``): ``make test``
    runs these tests in several workers, and two that looked at the ports at the same moment
    took one domain.  The claim lasts until this process asks for its next domain (its next
    test)."""
    from domains import claim, release

    while _claimed:  # the previous test of this process is over
        release(_claimed.pop())
    d, lock = claim(DOMAIN_RANGE, (os.getpid() + int(time.time())) % len(DOMAIN_RANGE))
    _claimed.append(lock)
    return d




def ros_env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO), env.get('PYTHONPATH', '')]).rstrip(
        os.pathsep)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('RMW_IMPLEMENTATION', None)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def namespace() -> str:
    """A namespace no other test run shares (the contract's topics are relative)."""
    return f'/t{uuid.uuid4().hex[:10]}'


class Procs:
    """Started processes; ``close()`` ends every one still running (SIGKILL after a grace)."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[str]:
        f = log.open('w')
        p = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=f, text=True,
                             cwd=str(log.parent))
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        end = time.monotonic() + 5.0
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
            if p.stdout:
                p.stdout.close()


def start_recorder(procs: Procs, env: dict[str, str], ns: str, bag: Path, log: Path,
                   *params: str) -> subprocess.Popen[str]:
    argv = [sys.executable, '-m', 'eha_control.ros.recorder_node', '--ros-args',
            '-r', f'__ns:={ns}', '-p', f'output_dir:={bag}']
    for p in params:
        argv += ['-p', p]
    return procs.start(argv, env, log)


def start_publisher(procs: Procs, env: dict[str, str], ns: str, log: Path,
                    *args: str) -> subprocess.Popen[str]:
    argv = [sys.executable, str(HERE / 'rate_publisher.py'), *args, '--ros-args',
            '-r', f'__ns:={ns}']
    return procs.start(argv, env, log)


def read_json_line(p: subprocess.Popen[str], timeout: float,
                   published: bool = False) -> dict[str, Any]:
    """Next JSON line of ``p``'s stdout (blocking up to ``timeout`` seconds); the
    publisher's ``{"published": true}`` (end of publishing) only if ``published``."""
    import select

    assert p.stdout is not None
    end = time.monotonic() + timeout
    while True:
        left = end - time.monotonic()
        if left <= 0:
            msg = f'no output from {p.args!r} within {timeout} s'
            raise TimeoutError(msg)
        r, _, _ = select.select([p.stdout], [], [], left)
        if r:
            line = p.stdout.readline()
            if not line:
                msg = f'{p.args!r} exited with {p.wait()} without output'
                raise RuntimeError(msg)
            if line.startswith('{') and (published or line.strip() != '{"published": true}'):
                return dict(json.loads(line))


def wait_exit(p: subprocess.Popen[str], timeout: float) -> int:
    return p.wait(timeout=timeout)


def bag_counts(bag: Path) -> dict[str, int]:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


def bag_samples(bag: Path) -> dict[str, tuple[int, list[int]]]:
    """topic -> (samples, [stamp of each message]) of every series topic in the bag (counted
    from the raw bytes with ``eha_msgs_py.cdr.trajectory_span``)."""
    from rosbags.highlevel import AnyReader

    from eha_msgs_py.cdr import trajectory_span
    from eha_msgs_py.contract import SERIES_TOPICS

    out: dict[str, tuple[int, list[int]]] = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections
                 if any(c.topic.endswith('/' + n) for n in SERIES_TOPICS)]
        for conn, _t, raw in reader.messages(connections=conns):
            stamp, n = trajectory_span(bytes(raw))
            total, stamps = out.get(conn.topic, (0, []))
            stamps.append(stamp)
            out[conn.topic] = (total + n, stamps)
    return out


def recorder_summary(bag: Path) -> dict[str, Any]:
    """The recorder's ``eha.recorder_summary`` from the bag's metadata.yaml."""
    import yaml

    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return dict(json.loads(info['custom_data']['eha.recorder_summary']))


def cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` from /proc [s]."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    ticks = os.sysconf('SC_CLK_TCK')
    return (int(fields[11]) + int(fields[12])) / ticks
