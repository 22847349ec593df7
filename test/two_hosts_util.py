"""Helpers for the two-host tests (issue 13): both sides of ``eha run --only``, their own
domains, a bag read back into figures, and a pair of network namespaces.

* ``claim_domain()``: a private ``ROS_DOMAIN_ID`` of 100-119 (the other ROS tests use 10-29
  through conftest's ``domain``; ``eha bench`` 70-89), claimed with a lock file as there;
* ``side_env`` / ``eha``: the environment and command of one side (``eha`` is the console
  script installed beside this interpreter, as a user types it);
* ``run_sides``: ``eha run --only plant`` and ``eha run --only control`` side by side, each
  with its own command prefix (``ip netns exec A``, ``env LD_PRELOAD=... FAKETIME=...``) and
  environment, both ended whatever happens; their JSON and stderr;
* ``bag_figures``: the samples a bag holds and the RMS tracking error, read from its
  ``joint_state_series``, ``sim/ground_truth`` and ``controller_state`` (as ``eha run``'s
  monitor joins them: by sample stamp, from 0.1 s on);
* ``Netns``: two namespaces joined by a veth pair with their own addresses and a multicast
  route each, removed on exit (also when the test fails); the veth's packet counters.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
DOMAINS = range(100, 120)
FAKETIME_LIB = Path('/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1')


@contextlib.contextmanager
def claim_domain() -> Iterator[int]:
    """A ROS_DOMAIN_ID of 100-119 with none of its DDS ports bound here, locked for the test."""
    from domains import claim, release

    d, lock = claim(DOMAINS, os.getpid() % len(DOMAINS))
    try:
        yield d
    finally:
        release(lock)


def side_env(domain: int, *, discovery: str = 'LOCALHOST', udp_only: bool = False,
             **extra: str) -> dict[str, str]:
    """One side's environment: its domain, discovery range, this tree on PYTHONPATH."""
    assert domain in DOMAINS, f'the two-host tests use ROS_DOMAIN_ID {DOMAINS}'
    env = {k: v for k, v in os.environ.items()
           if k not in ('ROS_STATIC_PEERS', 'FASTDDS_BUILTIN_TRANSPORTS', 'LD_PRELOAD',
                        'FAKETIME')}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE=discovery,
               PYTHONUNBUFFERED='1')
    env['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    if udp_only:  # no shared memory: the samples go through the network stack
        env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    env.update(extra)
    return env


def eha(*args: str) -> list[str]:
    """``eha ARGS``: the console script beside this interpreter (else ``python -m``)."""
    exe = Path(sys.executable).parent / 'eha'
    head = [str(exe)] if exe.is_file() else [sys.executable, '-m', 'eha_control.cli.main']
    return [*head, *args]


def _stop(p: subprocess.Popen[Any], wait: float = 15.0) -> None:
    for sig, t in ((signal.SIGINT, wait), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if p.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(t)


@dataclass
class Side:
    """One side's outcome: exit code, its JSON (``--json``), its stderr."""

    rc: int | None
    result: dict[str, Any]
    err: str
    wall_s: float

    def get(self, key: str, default: Any = None) -> Any:
        return self.result.get(key, default)

    def why(self, n: int = 2500) -> str:
        """For a failure message: each node's exit code, then ``eha run``'s report of a node
        that exited non-zero (its log's tail) if there is one, else the end of stderr."""
        i = self.err.find('exited with code')
        tail = self.err[max(0, self.err.rfind('\n', 0, i)):][:n] if i >= 0 else self.err[-n:]
        return f'rc {self.rc}, nodes {self.get("exit_codes")}: {tail}'


@dataclass
class Pair:
    plant: Side
    control: Side
    extra: dict[str, Any] = field(default_factory=dict)


class Running:
    """Both sides while they run: their processes, and an event set at the first progress
    line with t > 0 on either side (the loop runs)."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self.err: dict[str, list[str]] = {'plant': [], 'control': []}
        self.out: dict[str, list[str]] = {'plant': [], 'control': []}
        self.looping = threading.Event()
        self.t0 = time.monotonic()

    def _read(self, side: str, stream: Any, sink: list[str], progress: bool) -> None:
        for line in stream:
            sink.append(line)
            if progress:
                got = re.search(r't = +([0-9.]+) s', line)
                if got and float(got.group(1)) > 0.0:
                    self.looping.set()

    def start(self, side: str, cmd: list[str], env: dict[str, str]) -> None:
        p = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.procs[side] = p
        for stream, sink, progress in ((p.stdout, self.out[side], False),
                                       (p.stderr, self.err[side], True)):
            threading.Thread(target=self._read, args=(side, stream, sink, progress),
                             daemon=True).start()


def run_sides(plant_args: Sequence[str], control_args: Sequence[str], *, plant_env: dict[str, str],
              control_env: dict[str, str], plant_prefix: Sequence[str] = (),
              control_prefix: Sequence[str] = (), timeout: float = 120.0,
              during: Any = None) -> Pair:
    """``[prefix] eha run --only plant ARGS --json`` and the control side alike, at once;
    ``during(running)`` (a ``Running``) is called once both are started (e.g. to start a
    probe at ``running.looping``, or read counters).  Both are ended (SIGINT, SIGTERM,
    SIGKILL: their process groups) however this returns."""
    cmds = {'plant': [*plant_prefix, *eha('run', '--only', 'plant', '--json', *plant_args)],
            'control': [*control_prefix, *eha('run', '--only', 'control', '--json',
                                              *control_args)]}
    envs = {'plant': plant_env, 'control': control_env}
    run = Running()
    walls: dict[str, float] = {}
    extra: dict[str, Any] = {}
    try:
        for side in ('plant', 'control'):
            run.start(side, cmds[side], envs[side])
        if during is not None:
            extra['during'] = during(run)
        for side, p in run.procs.items():
            left = max(1.0, timeout - (time.monotonic() - run.t0))
            try:
                p.wait(left)
            except subprocess.TimeoutExpired:
                _stop(p)
            walls[side] = time.monotonic() - run.t0
    finally:
        for p in run.procs.values():
            _stop(p)
    time.sleep(0.2)  # (the reader threads drain the pipes)

    def side(name: str) -> Side:
        out, err = ''.join(run.out[name]), ''.join(run.err[name])
        try:
            result = json.loads(out) if out.strip() else {}
        except ValueError:
            result = {'unparsed_stdout': out[-2000:]}
        p = run.procs.get(name)
        return Side(p.returncode if p is not None else None, result, err,
                    walls.get(name, math.nan))

    return Pair(side('plant'), side('control'), extra)


# -- a bag read back ------------------------------------------------------------------------

def bag_figures(bag: Path, transient_s: float = 0.1) -> dict[str, Any]:
    """Samples of the bag's ``joint_state_series`` (distinct stamps), the RMS of x1 (ground
    truth) - x1d (``controller_state``) over the joined samples from ``transient_s`` on, and
    the samples each per-sample topic holds."""
    from eha_control.bag.scan import open_messages
    from eha_msgs_py import cdr
    from eha_msgs_py import contract as C

    series: set[int] = set()
    truth: dict[int, float] = {}
    ctrl: dict[int, float] = {}
    applied: set[int] = set()
    gt = [n for n, _ in C.GROUND_TRUTH_SIGNALS].index('x1')
    cs = [n for n, _ in C.CONTROLLER_SIGNALS].index('x1d')
    messages, how = open_messages(bag)
    for topic, _type, _t, data in messages:
        name = topic.lstrip('/')
        if name == C.JOINT_STATE_SERIES.name:
            series.update(s[0] for s in cdr.read_state_series_cdr(data, 'eha_joint'))
        elif name == C.GROUND_TRUTH.name:
            for stamp, p in cdr.read_signal_series_cdr(data)[1]:
                truth[stamp] = p[gt]
        elif name == C.CONTROLLER_STATE.name:
            for stamp, p in cdr.read_signal_series_cdr(data)[1]:
                ctrl[stamp] = p[cs]
        elif name == C.APPLIED_CURRENT.name:
            applied.update(s for s, _p in cdr.read_signal_series_cdr(data)[1])
    first = min(series) if series else 0
    t0 = first + int(transient_s * 1e9)
    e = [truth[s] - ctrl[s] for s in truth if s in ctrl and s >= t0 and ctrl[s] == ctrl[s]]
    return {'samples': len(series), 'first_stamp_ns': first, 'bag_intact': how['intact'],
            'ground_truth_samples': len(truth), 'controller_state_samples': len(ctrl),
            'applied_current_samples': len(applied), 'joined': len(e),
            'rms_e1_m': math.sqrt(sum(v * v for v in e) / len(e)) if e else None}


# -- two network namespaces ----------------------------------------------------------------------

def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20,
                          check=check)


class Netns:
    """Two network namespaces ``a`` and ``b`` joined by a veth pair (``a``: 10.213.0.1/24,
    ``b``: .2), loopback up, a multicast route on each veth (DDS discovery); removed by
    ``close`` (also for a half-made pair).  ``Netns.why_not()`` says why it cannot be made."""

    SUBNET = '10.213.0'

    def __init__(self, tag: str | None = None) -> None:
        tag = tag or f'{os.getpid() % 100000}'
        self.a, self.b = f'eha{tag}a', f'eha{tag}b'
        self.va, self.vb = f'veha{tag}a', f'veha{tag}b'  # (<= 15 characters)
        self.addr = {self.a: f'{self.SUBNET}.1', self.b: f'{self.SUBNET}.2'}
        self.made: list[str] = []

    @staticmethod
    def why_not() -> str:
        """'' if namespaces can be made here, else why not."""
        if shutil.which('ip') is None:
            return 'no `ip` command (iproute2)'
        probe = f'ehaprobe{os.getpid() % 100000}'
        r = _ip('netns', 'add', probe, check=False)
        if r.returncode:
            return f'`ip netns add` failed: {r.stderr.strip() or r.stdout.strip()}'
        _ip('netns', 'del', probe, check=False)
        return ''

    def __enter__(self) -> Netns:
        try:
            for ns in (self.a, self.b):
                _ip('netns', 'add', ns)
                self.made.append(ns)
                _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('link', 'add', self.va, 'type', 'veth', 'peer', 'name', self.vb)
            for ns, dev in ((self.a, self.va), (self.b, self.vb)):
                _ip('link', 'set', dev, 'netns', ns)
                _ip('-n', ns, 'addr', 'add', f'{self.addr[ns]}/24', 'dev', dev)
                _ip('-n', ns, 'link', 'set', dev, 'up', 'multicast', 'on')
                _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for ns in self.made:  # (deleting a namespace deletes the veth end in it, and its peer)
            _ip('netns', 'del', ns, check=False)
        self.made = []

    def prefix(self, ns: str) -> list[str]:
        return ['ip', 'netns', 'exec', ns]

    def counters(self, ns: str) -> dict[str, int]:
        """The packets and bytes through the veth end in ``ns``."""
        dev = self.va if ns == self.a else self.vb
        out = json.loads(_ip('-j', '-s', '-n', ns, 'link', 'show', 'dev', dev).stdout)
        st = out[0]['stats64']
        return {'rx_packets': st['rx']['packets'], 'tx_packets': st['tx']['packets'],
                'rx_bytes': st['rx']['bytes'], 'tx_bytes': st['tx']['bytes']}

    def netem(self, spec: Sequence[str]) -> str:
        """``tc qdisc add dev <veth> root netem SPEC`` on both ends; '' or why it failed."""
        for ns, dev in ((self.a, self.va), (self.b, self.vb)):
            r = subprocess.run(['ip', 'netns', 'exec', ns, 'tc', 'qdisc', 'add', 'dev', dev,
                                'root', 'netem', *spec], capture_output=True, text=True,
                               timeout=20, check=False)
            if r.returncode:
                return (r.stderr or r.stdout).strip()
        return ''


def faketime_why_not() -> str:
    """'' if libfaketime is installed (``make test-tools`` installs it with apt-get), else
    why not."""
    if FAKETIME_LIB.is_file():
        return ''
    return f'{FAKETIME_LIB} is missing (Debian package faketime)'


class NodeProc:
    """One node process (``python -m MODULE ARGS``) with ``env``, its output in a log file;
    ``stop()`` ends it (SIGINT, SIGTERM, SIGKILL) and gives its exit code."""

    def __init__(self, module: str, args: Sequence[str], env: dict[str, str], log: Path) -> None:
        self.log_path = log
        self._log = log.open('wb')
        self.proc = subprocess.Popen([sys.executable, '-m', module, *args], env=env, cwd=REPO,
                                     stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding='utf-8', errors='replace')

    def wait_for(self, text: str, timeout: float) -> bool:
        """Until ``text`` is in the output (True) or ``timeout`` s passed or it ended."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.05)
        return False

    def stop(self, wait: float = 10.0) -> int | None:
        _stop(self.proc, wait)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode
