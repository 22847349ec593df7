"""Helpers for the safety and driver tests (test/test_safety_*.py, test/test_driver*.py).

Real processes, real DDS, like ``ros_util`` — but in ROS_DOMAIN_ID 50-69 (this suite's own
range), each test its own domain and its own ``rclpy`` Context; every process is ended.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from eha_msgs_py import contract as C
import ros_util  # noqa: E402
from ros_util import REPO, STABLE_SETS, params_with, write_params  # noqa: F401

DOMAINS = range(50, 70)


def env(domain: int) -> dict[str, str]:
    assert domain in DOMAINS, 'safety/driver tests use ROS_DOMAIN_ID 50-69'
    e = dict(os.environ)
    e['ROS_DOMAIN_ID'] = str(domain)
    e['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    e.pop('ROS_STATIC_PEERS', None)
    e['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in e.get('PYTHONPATH', '').split(os.pathsep) if p])
    e['PYTHONUNBUFFERED'] = '1'
    return e


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Proc:
    """One process (own session, log file); ``stop()`` SIGINT -> SIGTERM -> SIGKILL."""

    def __init__(self, name: str, cmd: list[str], domain: int, log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = self.log_path.open('wb')
        self.proc = subprocess.Popen(cmd, env=env(domain), stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     cwd=REPO)

    @classmethod
    def node(cls, name: str, module: str, params: Path, domain: int, log_dir: Path,
             *ros: str, lockstep: bool = False) -> Proc:
        cmd = [sys.executable, '-m', module, '--ros-args', '--params-file', str(params),
               '-p', f'use_sim_time:={"true" if lockstep else "false"}', *ros]
        return cls(name, cmd, domain, log_dir)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding='utf-8', errors='replace')

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(10.0)

    def stop(self, timeout: float = 10.0) -> int | None:
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0),
                          (signal.SIGKILL, 3.0)):
            if self.proc.poll() is not None:
                break
            self.proc.send_signal(sig)
            try:
                self.proc.wait(wait)
                break
            except subprocess.TimeoutExpired:
                pass
        self._log.close()
        return self.proc.returncode


def stop_all(procs: Iterable[Proc]) -> dict[str, int | None]:
    return {p.name: p.stop() for p in procs}


def children(pid: int) -> dict[int, str]:
    """{child pid: command line} of a process (Linux /proc)."""
    out = {}
    try:
        kids = Path(f'/proc/{pid}/task/{pid}/children').read_text().split()
    except OSError:
        return out
    for k in kids:
        try:
            out[int(k)] = Path(f'/proc/{k}/cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            pass
    return out


class Listener(ros_util.Listener):
    """In-test rclpy node (own Context): subscriptions saving (receive time ns, msg),
    publishers and service clients on demand."""

    DOMAINS = DOMAINS
    NAME = 'eha_safety_test'
    SPIN_S = 0.02

    def __init__(self, domain: int, topics: Iterable[Any] = (), depth: int = 10000) -> None:
        super().__init__(domain, topics, depth)

    def _saver(self, name: str) -> Any:
        def save(msg: Any) -> None:
            t = time.time_ns()
            with self.lock:
                self.messages[name].append((t, msg))
        return save

    def publisher(self, topic: Any) -> Any:
        return self.node.create_publisher(topic.type, topic.name, topic.qos())

    def msgs(self, name: str) -> list[Any]:
        return [m for _, m in self.get(name)]

    def call(self, service: Any, timeout: float = 10.0) -> Any:
        clients = self.__dict__.setdefault('_clients', {})
        cli = clients.get(service.name)
        if cli is None:
            cli = clients[service.name] = self.node.create_client(service.type, service.name)
        if not cli.wait_for_service(timeout_sec=timeout):
            msg = f'service {service.name} not available'
            raise TimeoutError(msg)
        fut = cli.call_async(service.type.Request())
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        return fut.result()


def diag_values(msgs: list[Any], name_prefix: str) -> dict[str, str]:
    """Key/values of the newest /diagnostics status whose name starts with ``name_prefix``."""
    for m in reversed(msgs):
        for st in m.status:
            if st.name.startswith(name_prefix):
                out = {kv.key: kv.value for kv in st.values}
                out['_level'] = str(int.from_bytes(st.level, 'little') if isinstance(
                    st.level, bytes) else int(st.level))
                out['_message'] = st.message
                return out
    return {}


class Responder:
    """In-test controller: answers every ``joint_state_series`` message with a horizon of
    ``self.u`` A (None: silent) for the ``horizon`` samples after its newest one."""

    def __init__(self, lis: Listener, joint: str = 'eha_joint', horizon: int = 16,
                 dt_ns: int = 1_000_000) -> None:
        self.joint = joint
        self.u: float | None = None
        self.horizon = horizon
        self.dt_ns = dt_ns
        self.pub = lis.publisher(C.VALVE_COMMAND)
        self.latest = 0  #: stamp of the newest sample received [ns]
        self.x = (0.0, 0.0)  #: (x1, x2) of that sample
        lis.node.create_subscription(C.JOINT_STATE_SERIES.type, C.JOINT_STATE_SERIES.name,
                                     self.on_series, C.JOINT_STATE_SERIES.qos())

    def command(self, answered_ns: int, u: float) -> Any:
        """The horizon answering ``answered_ns``: ``u`` for each of the next samples."""
        return C.make_horizon(answered_ns, self.joint,
                              [(i * self.dt_ns, u) for i in range(1, self.horizon + 1)])

    def on_series(self, msg: Any) -> None:
        last = msg.points[-1]
        self.latest = (C.time_to_ns(msg.header.stamp) + last.time_from_start.sec * 1_000_000_000
                       + last.time_from_start.nanosec)
        self.x = (last.positions[0], last.velocities[0])
        if self.u is not None:
            self.pub.publish(self.command(self.latest, self.u))
