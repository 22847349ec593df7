"""Shared helpers for the ROS tests (test/test_ros_*.py): real node processes, real DDS.

Every test gets a private ``ROS_DOMAIN_ID`` (10-29 on this machine; the ``domain`` fixture of
conftest.py) and discovery limited to localhost; every process a test starts is ended by the
test (``NodeProcess.stop``), and every in-test listener has its own ``rclpy.Context``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
PAPER = REPO / 'config' / 'paper.yaml'

#: a configuration that is stable at 1 kHz with one sample of delay (checked offline in
#: test_ros_lockstep.py): pole placement with delay compensation
STABLE_SETS = (
    'eha_controller.design=poles',
    'eha_controller.pole_real=200.0',
    'eha_controller.pole_wn=400.0',
    'eha_controller.delay_comp=1',
)

#: node name -> python module (what ``ros2 run eha_joint <exe>`` starts)
MODULES = {
    'eha_sim': 'eha_sim.ros.sim_node',
    'eha_controller': 'eha_control.ros.controller_node',
    'eha_reference': 'eha_control.ros.reference_node',
}


def eha_run_cmd(*args: str) -> list[str]:
    """``eha run ARGS`` as a subprocess command, without the recorder when it can be
    switched off (these tests are about the three control nodes)."""
    from eha_control.cli.run import build_parser

    extra = ['--no-record'] if '--no-record' in build_parser().format_help() else []
    return [sys.executable, '-m', 'eha_control.cli.main', 'run', *args, *extra]


def ros_env(domain: int) -> dict[str, str]:
    """Environment for a child process in ``domain`` (10-29 here), localhost discovery."""
    assert 10 <= domain <= 29, 'ROS tests use ROS_DOMAIN_ID 10-29 on this machine'
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_STATIC_PEERS', None)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    env['PYTHONUNBUFFERED'] = '1'
    return env


def params_with(sets: Iterable[str] = STABLE_SETS, base: Path = PAPER) -> dict[str, Any]:
    """Validated ``{node: {name: value}}`` = ``base`` + ``NODE.PARAM=VALUE`` overrides."""
    from eha_control import params as P

    values = P.load_params(base)
    for s in sets:
        P.parse_override(s, values)
    return values


def write_params(path: Path, values: dict[str, dict[str, Any]]) -> Path:
    """Write ``values`` as one ROS 2 params file (one section per node)."""
    doc = {node: {'ros__parameters': dict(v)} for node, v in values.items()}
    path.write_text(yaml.safe_dump(doc, sort_keys=True), encoding='utf-8')
    return path


def poll(pred: Any, timeout: float = 5.0, period: float = 0.02) -> bool:
    """``pred()`` asked every ``period`` s until it is true or ``timeout`` s have passed;
    its last answer."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())


class NodeProcess:
    """One node in its own process (own session); output to a log file; ``stop()`` ends it."""

    def __init__(self, name: str, args: list[str], domain: int, log_dir: Path,
                 module: str | None = None) -> None:
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = self.log_path.open('wb')
        cmd = [sys.executable, '-m', module or MODULES[name], *args]
        self.proc = subprocess.Popen(cmd, env=ros_env(domain), stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding='utf-8', errors='replace')

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def cpu_s(self) -> float | None:
        """User + system CPU time so far [s] (from /proc)."""
        try:
            fields = Path(f'/proc/{self.pid}/stat').read_text().rsplit(')', 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')

    def dump_stacks(self) -> None:
        """A node still running: its threads' stacks into its log (SIGUSR1, faulthandler in
        ``run_nodes``), so that a failure shows where it was stuck."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGUSR1)
            time.sleep(0.5)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then (its stacks in the log) SIGTERM, then SIGKILL; the exit code."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0),
                          (signal.SIGKILL, 3.0)):
            if self.proc.poll() is not None:
                break
            if sig == signal.SIGTERM:
                self.dump_stacks()
            self.proc.send_signal(sig)
            if self.wait(wait) is not None:
                break
        self._log.close()
        return self.proc.returncode


def start_nodes(names: Iterable[str], domain: int, params_file: Path, log_dir: Path, *,
                lockstep: bool, extra: dict[str, list[str]] | None = None
                ) -> dict[str, NodeProcess]:
    """Start nodes with ``--ros-args --params-file FILE -p use_sim_time:=...`` (+ extra)."""
    extra = extra or {}
    procs = {}
    for n in names:
        args = ['--ros-args', '--params-file', str(params_file),
                '-p', f'use_sim_time:={"true" if lockstep else "false"}', *extra.get(n, [])]
        procs[n] = NodeProcess(n, args, domain, log_dir)
    return procs


def stop_all(procs: dict[str, NodeProcess]) -> dict[str, int]:
    return {n: p.stop() for n, p in procs.items()}


class Listener:
    """An in-test rclpy node (own Context) collecting messages from contract topics.

    Subclasses (test/safety_util.py) set their own domain range, node name, spin period and
    what ``_saver`` stores; ``msgs`` is what ``wait_until`` hands to its predicate."""

    DOMAINS = range(10, 30)
    NAME = 'eha_test_listener'
    SPIN_S = 0.05

    def __init__(self, domain: int, topics: Iterable[Any], depth: int = 5000,
                 name: str | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import QoSProfile

        assert domain in self.DOMAINS
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name or self.NAME, context=self.context)
        self.messages: dict[str, list[Any]] = {}
        self.lock = threading.Lock()
        for topic in topics:
            q = topic.qos()
            qos = QoSProfile(history=q.history, depth=max(depth, q.depth),
                             reliability=q.reliability, durability=q.durability)
            self.messages[topic.name] = []
            self.node.create_subscription(topic.type, topic.name, self._saver(topic.name), qos)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _saver(self, name: str) -> Any:
        def save(msg: Any) -> None:
            with self.lock:
                self.messages[name].append(msg)
        return save

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=self.SPIN_S)

    def get(self, name: str) -> list[Any]:
        with self.lock:
            return list(self.messages[name])

    def msgs(self, name: str) -> list[Any]:
        return self.get(name)

    def wait_for(self, name: str, count: int, timeout: float) -> list[Any]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self.get(name)
            if len(got) >= count:
                return got
            time.sleep(0.05)
        return self.get(name)

    def wait_until(self, name: str, done: Any, timeout: float) -> list[Any]:
        """Messages of ``name`` once ``done(messages)`` is true (or at the timeout)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self.msgs(name)
            if done(got):
                return got
            time.sleep(self.SPIN_S)
        return self.msgs(name)

    def close(self) -> None:
        import rclpy

        self._stop = True
        self.thread.join(5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Listener:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def series_points(msgs: Iterable[Any]) -> dict[int, tuple[float, ...]]:
    """{sample stamp_ns: positions} of received series messages (``JointTrajectory``: the
    contract's observation topics), the first copy of each sample."""
    out: dict[int, tuple[float, ...]] = {}
    for m in msgs:
        base = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        for p in m.points:
            t = base + p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec
            out.setdefault(t, tuple(p.positions))
    return out


def samples_at_least(n: int) -> Any:
    """A ``Listener.wait_until`` predicate: the series messages hold ``n`` samples or more
    (the observation topics carry several samples per message)."""
    return lambda msgs: sum(len(m.points) for m in msgs) >= n


def has_sample(stamp_ns: int) -> Any:
    """A ``Listener.wait_until`` predicate: a series message holds the sample ``stamp_ns``."""
    def pred(msgs: list[Any]) -> bool:
        return stamp_ns in series_points(msgs[-3:]) or stamp_ns in series_points(msgs)
    return pred
