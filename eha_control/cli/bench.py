"""``eha bench`` — measure the loop against its limits; prints one JSON object.

Phases (one invocation, every child process ended before it returns):

* ``pure``: ``controller_step_us`` (median per-call time of ``Controller.step`` with the
  packaged ``config/eha.yaml``, fed the states, references of a recorded offline run),
  ``sim_step_us`` (one 1 ms ``Plant.advance``), ``offline_realtime_factor`` (``eha sim``'s
  ``offline.simulate``: 2 s at 1 kHz, delay 1, simulated seconds per wall second) — with
  ``time.perf_counter``, medians over many blocks in each of ``PURE_PROCESSES`` fresh
  interpreters, then the median over those (``pure_per_process`` has each one's figures:
  one process's figure can sit 40 % above the others', from its memory layout or the
  machine's neighbours, and stay there for the whole process);
* ``executors``: a minimal 1 kHz ping/pong pair (two processes, ``sensor_msgs/JointState``,
  reliable depth 10) spun by the default ``SingleThreadedExecutor`` and by the
  ``EventsExecutor`` the nodes use, back to back in the same run: achieved rate, RTT and CPU
  per process, and the CPU ratio (the nodes have no executor switch, so this is standalone);
* the realtime phases (``REALTIME_PHASES``): ``eha run --mode realtime --json`` in a process
  of its own — M = 1 and the default (config/eha.yaml), each without and with the recorder;
  the default for case 2, beside ``stress-ng --cpu 2`` (``--stress-duration``), with
  SCHED_FIFO, in one process, and on the emulator path.  Each phase reports RMS e1 beside its
  **offline twin** (``offline.simulate`` with the parameters that ``eha run`` resolved: the
  same seed, case and loop timing), the samples by source (fresh, buffered, uncovered), the
  round trip, the CPU of every process (``cpu_percent_total``; ``..._scaled``: in cores of
  the machine a CPU quota such as ``robot-class``'s stands for), the start-up
  (``first_sample_s``) and, with the recorder, the bag's completeness and the recorder's lag;
* ``realtime_comparison``: those figures of every realtime phase side by side;
* ``lockstep`` and ``lockstep_one_process``: ``eha run --mode lockstep`` samples per second,
  three processes and one (``lockstep_samples_per_s``, ``..._one_process``).  Both include
  ``eha run``'s monitor, a fourth process that receives two topics per sample;
* ``lockstep_nodes_only``: the loop's own lockstep throughput, the node processes started
  directly (three, and ``eha_composed``) with no monitor: ``lockstep_nodes_only_samples_per_s``
  and ``..._one_process``.

``--runs N`` repeats every phase N times and reports the median of every number (the
per-run values under ``per_run``).  ``--duration`` bounds each realtime phase (default 5 s);
the whole default bench takes about 90 s.  Progress goes to stderr.

ROS_DOMAIN_ID: a free one of 70-89 per phase (``EHA_BENCH_DOMAINS=lo-hi`` to change).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ['PURE_PROCESSES', 'main', 'measure_pure', 'measure_pure_processes', 'merge_runs']

PURE_PROCESSES = 5  #: fresh interpreters the pure figures are the median over

_PROBE_MODULE = 'eha_control.cli.bench'
#: single: rclpy's default SingleThreadedExecutor; events: the EventsExecutor as the nodes
#: spin it (spin_once(timeout_sec=0.1) in a loop); events_future: the EventsExecutor looping
#: on spin_until_future_complete(stop, timeout_sec=0.1) (stays in C++ between events)
_EXECUTORS = ('single', 'events', 'events_future')


# ---------------------------------------------------------------------------------------
# helpers
def _err(text: str) -> None:
    print(f'eha bench: {text}', file=sys.stderr, flush=True)


def _domains() -> range:
    spec = os.environ.get('EHA_BENCH_DOMAINS', '70-89')
    lo, hi = (int(v) for v in spec.split('-', 1))
    return range(lo, hi + 1)


_used_domains: set[int] = set()


def _free_domain() -> int:
    """A domain of 70-89 whose DDS ports nobody has bound, not used by this bench yet."""
    from eha_control.cli.bringup import bound_udp_ports, domain_in_use

    bound = bound_udp_ports()
    doms = list(_domains())
    start = os.getpid() % len(doms)
    order = doms[start:] + doms[:start]
    for d in order:
        if d not in _used_domains and not domain_in_use(d, bound):
            _used_domains.add(d)
            return d
    _used_domains.clear()
    return order[0]


def cpu_seconds(pid: int | str = 'self') -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _percentiles_us(values_ns: list[int]) -> dict[str, float | None]:
    if not values_ns:
        return {'p50': None, 'p99': None, 'max': None}
    import numpy as np

    a = np.asarray(values_ns, dtype=float) * 1e-3
    return {'p50': float(np.percentile(a, 50)), 'p99': float(np.percentile(a, 99)),
            'max': float(a.max())}


def _r(v: Any, nd: int = 3) -> Any:
    return None if v is None else round(float(v), nd)


def machine() -> dict[str, Any]:
    import importlib.metadata as md

    try:
        rclpy_version = md.version('ros-jazzy-rclpy')
    except md.PackageNotFoundError:
        rclpy_version = None
    return {
        'cores': os.cpu_count(),
        'python': platform.python_version(),
        'rclpy': rclpy_version,
        'rmw': os.environ.get('RMW_IMPLEMENTATION') or 'rmw_fastrtps_cpp (default)',
        'load_average_at_start': [round(v, 2) for v in os.getloadavg()],
        'platform': platform.platform(),
        'other_eha_processes_at_start': _other_eha_processes(),
        #: ns per ``s += i`` iteration (the loop robot-class times; 110 ns is its reference)
        'python_loop_ns': _r(python_loop_ns(), 1),
        'cpu_quota_cores': _r(cpu_quota_cores(), 3),
    }


def python_loop_ns(n: int = 300_000, runs: int = 5) -> float:
    """This machine's Python speed: the best of ``runs`` timings of ``for i in range(n):
    s += i``, ns per iteration (under a CPU quota this reads faster than the quota allows:
    the quota throttles whole periods, the loop fits in one)."""
    best = math.inf
    for _ in range(runs):
        t = time.perf_counter()
        s = 0
        for i in range(n):
            s += i
        best = min(best, time.perf_counter() - t)
    return best / n * 1e9


def _other_eha_processes() -> int:
    """Processes of this package (nodes, eha commands, tests) already running: context for
    the figures on a machine shared with other runs."""
    n = 0
    me = os.getpid()
    for d in Path('/proc').iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        try:
            cmd = (d / 'cmdline').read_bytes().replace(b'\0', b' ')
        except OSError:
            continue
        if b'eha_' in cmd or b'bin/eha ' in cmd or b'pytest' in cmd:
            n += 1
    return n


# ---------------------------------------------------------------------------------------
# pure parts
def _blocks(fn: Any, n_items: int, block: int, repeats: int) -> float:
    """Median over blocks of the time per item [us]; ``fn(i0, i1)`` runs items i0..i1-1."""
    per: list[float] = []
    clock = time.perf_counter
    for _ in range(repeats):
        for i0 in range(0, n_items - block + 1, block):
            t0 = clock()
            fn(i0, i0 + block)
            per.append((clock() - t0) / block * 1e6)
    return statistics.median(per)


def measure_pure(repeats: int = 5) -> dict[str, Any]:
    """controller_step_us, sim_step_us, offline_realtime_factor (medians)."""
    from eha_control import params as P
    from eha_control.analysis.offline import simulate
    from eha_control.core.baselines import make_controller
    from eha_control.params import reference_from
    from eha_sim.config import plant_config
    from eha_sim.plant import Plant

    values = P.load_params(P.config_path('eha.yaml'))
    duration = 2.0
    # offline closed loop, as `eha sim` runs it (2 s at 1 kHz, one sample of delay)
    walls, cpus = [], []
    res = None
    for _ in range(max(3, repeats)):
        t0, c0 = time.perf_counter(), time.thread_time()
        res = simulate(values, duration, delay=1)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - c0)
    assert res is not None
    wall = statistics.median(walls)
    n = len(res.t)

    # controller: the states and references the offline run fed it, a fresh controller per
    # pass (the same branch mix as in the loop)
    ys = [tuple(map(float, row)) for row in res.y]
    ts = [float(v) for v in res.t]
    ctrl0 = make_controller(values['eha_controller'])
    reference = reference_from(values['eha_reference'])
    refs = [reference.sample(ctrl0.ref_time(t)) for t in ts]
    state = {'c': ctrl0}

    def run_ctrl(i0: int, i1: int) -> None:
        step = state['c'].step
        for i in range(i0, i1):
            y = ys[i]
            step(ts[i], y[0], y[1], y[2], refs[i])

    ctrl_us: list[float] = []
    for _ in range(repeats):
        state['c'] = make_controller(values['eha_controller'])
        ctrl_us.append(_blocks(run_ctrl, n, 100, 1))
    # plant: one 1 ms advance with the currents the run applied
    ua = [float(v) for v in res.u_applied]
    pstate = {'p': Plant(plant_config(values['eha_sim']))}

    def run_plant(i0: int, i1: int) -> None:
        adv = pstate['p'].advance
        for i in range(i0, i1):
            adv(ua[i])

    sim_us: list[float] = []
    for _ in range(repeats):
        pstate['p'] = Plant(plant_config(values['eha_sim']))
        sim_us.append(_blocks(run_plant, n - 1, 100, 1))
    return {
        'controller_step_us': _r(statistics.median(ctrl_us)),
        'sim_step_us': _r(statistics.median(sim_us)),
        'offline_realtime_factor': _r(duration / wall, 2),
        # the same over this thread's CPU time: what the code costs, less what the other
        # processes on a shared machine take from it
        'offline_realtime_factor_cpu': _r(duration / statistics.median(cpus), 2),
        'offline_wall_s': _r(wall, 4),
        'offline_samples': n,
    }


def measure_pure_processes(n: int = PURE_PROCESSES) -> dict[str, Any]:
    """``measure_pure`` in ``n`` fresh interpreters, one after the other: the median of every
    figure, and each process's figures under ``pure_per_process``."""
    root = str(Path(__file__).resolve().parents[2])  # this tree, also under PYTHONPATH A/B
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([root] + [v for v in [env.get('PYTHONPATH')] if v])
    code = 'import json; from eha_control.cli.bench import measure_pure; ' \
           'print(json.dumps(measure_pure()))'
    runs = []
    for _ in range(n):
        out = subprocess.run([sys.executable, '-c', code], env=env, cwd=root, check=True,
                             capture_output=True, text=True, timeout=300).stdout
        runs.append(json.loads(out.strip().splitlines()[-1]))
    merged = merge_runs(runs)
    merged['pure_per_process'] = {k: [r[k] for r in runs] for k in
                                  ('controller_step_us', 'sim_step_us',
                                   'offline_realtime_factor')}
    return merged


# ---------------------------------------------------------------------------------------
# executor probe: ping (1 kHz timer -> 'bench_ping', RTT from 'bench_pong') and pong (echo)
def _probe_messages(batch: int) -> tuple[Any, Any]:
    """(message type, ``make(k)``: a new message carrying the sequence number ``k``, built as
    a node builds one) for ``batch`` samples per message."""
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    def make(k: float) -> Any:
        if batch == 1:
            m = JointState()
            m.name = ['eha_joint']
            m.position, m.velocity, m.effort = [k], [0.0], [0.0]
            return m
        m = JointTrajectory()
        m.joint_names = ['eha_joint']
        pts = []
        for i in range(batch):
            pt = JointTrajectoryPoint()
            pt.positions, pt.velocities, pt.effort = [k if i == 0 else 0.0], [0.0], [0.0]
            pt.time_from_start.nanosec = i * 1_000_000
            pts.append(pt)
        m.points = pts
        return m

    return (JointState if batch == 1 else JointTrajectory), make


class _Probe:
    """One side of the executor probe (``eha bench --probe ping|pong``): pong echoes every
    message; ping publishes one on a timer, times the replies and ends with a stop message."""

    def __init__(self, node: Any, opts: argparse.Namespace, done: Any) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.node, self.opts, self.done = node, opts, done
        self.batch = opts.batch
        self.mtype, self.make = _probe_messages(self.batch)
        self.rate = opts.rate / self.batch  # messages per second
        self.qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.out: dict[str, Any] = {'role': opts.role, 'executor': opts.executor}
        self.st: dict[str, Any] = {'n': 0, 'k': 0, 'started': False, 'c0': 0.0, 'w0': 0,
                                   'w1': 0, 'since': None}
        self.sent: dict[int, int] = {}
        self.rtts: list[int] = []
        #: receipt times of the replies: a gap longer than the loop's command_timeout is
        #: what trips the plant's watchdog (its newest horizon ages out before the next)
        self.replies: list[int] = []
        if opts.role == 'pong':
            self.pub = node.create_publisher(self.mtype, 'bench_pong', self.qos)
            node.create_subscription(self.mtype, 'bench_ping', self.on_ping, self.qos)
        elif opts.role == 'listen':  # the recorder's minimum: every message of both topics
            node.create_subscription(self.mtype, 'bench_ping', self.on_heard_ping, self.qos)
            node.create_subscription(self.mtype, 'bench_pong', self.on_heard, self.qos)
        else:
            self.pub = node.create_publisher(self.mtype, 'bench_ping', self.qos)
            self.sub = node.create_subscription(self.mtype, 'bench_pong', self.on_pong,
                                                self.qos)
            node.create_timer(1.0 / self.rate, self.tick)

    def seq(self, m: Any) -> float:
        return m.position[0] if self.batch == 1 else m.points[0].positions[0]

    def on_ping(self, msg: Any) -> None:
        self.pub.publish(msg)
        self.on_heard_ping(msg)

    def on_heard(self, _msg: Any) -> None:
        """Count a message; the CPU clock starts at the first."""
        st = self.st
        st['n'] += 1
        if st['n'] == 1:
            st['c0'], st['w0'] = time.process_time(), time.monotonic_ns()

    def on_heard_ping(self, msg: Any) -> None:
        """``on_heard``; at ping's stop message, this side's CPU and count, and done."""
        self.on_heard(msg)
        if self.seq(msg) < 0.0:
            st = self.st
            self.out['cpu_percent'] = (100.0 * (time.process_time() - st['c0'])
                                       / max(1e-9, (time.monotonic_ns() - st['w0']) * 1e-9))
            self.out['received'] = st['n']
            self.done.set_result(True)

    def on_pong(self, m: Any) -> None:
        t = self.sent.pop(int(self.seq(m)), None)
        if t is not None:
            now = time.monotonic_ns()
            self.rtts.append(now - t)
            self.replies.append(now)

    def _matched(self) -> bool:
        """The other side matched (and 0.3 s passed for its matching to settle)."""
        st = self.st
        if self.pub.get_subscription_count() < 1 or self.sub.get_publisher_count() < 1:
            st['since'] = None
            return False
        now = time.monotonic()
        if st['since'] is None:
            st['since'] = now
        return now - st['since'] >= 0.3

    def tick(self) -> None:
        st = self.st
        if not st['started']:
            if not self._matched():
                return
            st['started'] = True
            st['c0'], st['w0'] = time.process_time(), time.monotonic_ns()
        k = st['k']
        if k >= round(self.opts.duration * self.rate):
            if not st['w1']:
                st['w1'], st['c1'] = time.monotonic_ns(), time.process_time()
                self.pub.publish(self.make(-1.0))
                st['stop_at'] = time.monotonic()
            elif time.monotonic() - st['stop_at'] > 0.2 and not self.done.done():
                self.done.set_result(True)
            return
        m = self.make(float(k))  # a new message each time, as a node builds one
        self.sent[k] = time.monotonic_ns()
        self.pub.publish(m)
        st['k'] = k + 1

    def result(self) -> dict[str, Any]:
        """What the ping side measured (the pong side: its CPU and count)."""
        out, st = self.out, self.st
        if self.opts.role != 'ping' or not st.get('w1'):
            return out
        wall = (st['w1'] - st['w0']) * 1e-9
        out['sent'] = st['k']
        out['rate_hz'] = (st['k'] - 1) / wall if wall > 0 else None  # messages/s
        out['cpu_percent'] = 100.0 * (st['c1'] - st['c0']) / wall if wall > 0 else None
        out['returned'] = len(self.rtts)
        p = _percentiles_us(self.rtts)
        out['rtt_p50_us'], out['rtt_p99_us'] = p['p50'], p['p99']
        out['rtt_max_us'] = max(self.rtts) * 1e-3 if self.rtts else None
        gaps = [b - a for a, b in zip(self.replies, self.replies[1:])]
        out['reply_gap_max_us'] = max(gaps) * 1e-3 if gaps else None
        # reply gaps longer than these (the default loop's plant trips its watchdog when no
        # command arrives for command_timeout = 10 ms: docs/performance.md)
        out['reply_gaps_over_ms'] = {str(ms): sum(g > ms * 1_000_000 for g in gaps)
                                     for ms in (7, 10, 15)}
        return out


def _probe_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog='eha bench --probe')
    ap.add_argument('role', choices=('ping', 'pong', 'listen'))
    ap.add_argument('--executor', choices=_EXECUTORS, required=True)
    ap.add_argument('--duration', type=float, default=2.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--batch', type=int, default=1, help='samples per message: 1 sends a '
                    'JointState per sample, N > 1 a JointTrajectory of N points every N samples')
    opts = ap.parse_args(argv)

    import gc

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f'eha_bench_{opts.role}')
    done = Future()
    probe = _Probe(node, opts, done)
    ex: Any = SingleThreadedExecutor() if opts.executor == 'single' else EventsExecutor()
    ex.add_node(node)
    gc.collect()
    gc.freeze()
    deadline = time.monotonic() + opts.duration + 30.0
    try:
        while not done.done() and time.monotonic() < deadline:
            if opts.executor == 'events_future':
                ex.spin_until_future_complete(done, timeout_sec=0.1)
            else:
                ex.spin_once(timeout_sec=0.1)  # the loop the nodes use (runtime.run_node)
    finally:
        out = probe.result()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    print(json.dumps(out), flush=True)
    return 0 if done.done() else 1


def _stop_procs(procs: list[subprocess.Popen[bytes]]) -> None:
    import signal

    for sig, wait in ((signal.SIGINT, 3.0), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        alive = [p for p in procs if p.poll() is None]
        if not alive:
            return
        for p in alive:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
        end = time.monotonic() + wait
        while time.monotonic() < end and any(p.poll() is None for p in alive):
            time.sleep(0.02)


def measure_executor(kind: str, duration: float, batch: int = 1,
                     listener: bool = False) -> dict[str, Any]:
    """The ping/pong probe; ``listener``: a third process takes every message of both
    topics, as the recorder takes the loop's two."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(_free_domain())
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    cmd = [sys.executable, '-m', _PROBE_MODULE, '--probe']
    procs: list[subprocess.Popen[bytes]] = []
    try:
        args = ['--executor', kind, '--duration', str(duration), '--batch', str(batch)]
        pong = subprocess.Popen([*cmd, 'pong', *args],
                                env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        procs.append(pong)
        listen = None
        if listener:
            listen = subprocess.Popen([*cmd, 'listen', *args], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                      start_new_session=True)
            procs.append(listen)
        ping = subprocess.Popen([*cmd, 'ping', *args],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        procs.append(ping)
        timeout = duration + 40.0
        out_ping, _ = ping.communicate(timeout=timeout)
        out_pong, _ = pong.communicate(timeout=10.0)
        out_listen = listen.communicate(timeout=10.0)[0] if listen is not None else b''
    except subprocess.TimeoutExpired:
        return {'error': 'timed out'}
    finally:
        _stop_procs(procs)
    try:
        a = json.loads(out_ping.decode().strip().splitlines()[-1])
        b = json.loads(out_pong.decode().strip().splitlines()[-1])
        c = json.loads(out_listen.decode().strip().splitlines()[-1]) if listener else None
    except (ValueError, IndexError):
        return {'error': 'no result from the probe processes'}
    cpu = [a.get('cpu_percent'), b.get('cpu_percent')]
    names = ['ping', 'pong']
    if c is not None:
        cpu.append(c.get('cpu_percent'))
        names.append('listen')
    out = {
        'samples_per_message': batch,
        'rate_hz': _r(a.get('rate_hz')),
        'rtt_p50_us': _r(a.get('rtt_p50_us'), 1),
        'rtt_p99_us': _r(a.get('rtt_p99_us'), 1),
        'rtt_max_us': _r(a.get('rtt_max_us'), 1),
        'reply_gap_max_us': _r(a.get('reply_gap_max_us'), 1),
        'reply_gaps_over_ms': a.get('reply_gaps_over_ms'),
        'returned': a.get('returned'),
        'sent': a.get('sent'),
        'cpu_percent': {n: _r(v, 1) for n, v in zip(names, cpu)},
        'cpu_percent_total': _r(sum(v for v in cpu if v is not None), 1)
        if all(v is not None for v in cpu) else None,
    }
    if c is not None:
        out['listener_received'] = c.get('received')
    return out


def measure_executors(duration: float, batch_duration: float | None = None
                       ) -> dict[str, Any]:
    """The bare rclpy ping/pong per executor (``duration`` each) and, for
    ``batch_duration`` (default ``duration``), at the default loop's message rate: the floor
    the realtime phases are judged against (its ``reply_gaps_over_ms`` beside their
    ``watchdog_trips``)."""
    batch_duration = duration if batch_duration is None else batch_duration
    out: dict[str, Any] = {}
    for kind in _EXECUTORS:
        _err(f'executor probe: {kind}, {duration:g} s at 1 kHz')
        out[kind] = measure_executor(kind, duration)
    from eha_control import params as P

    m = P.load_params(P.config_path('eha.yaml'))['eha_sim']['samples_per_message']
    _err(f'executor probe: events, {batch_duration:g} s of {m}-sample JointTrajectory messages '
         f'at {1000 // m} Hz (the floor of the default loop\'s message rate)')
    out['events_batch'] = measure_executor('events', batch_duration, batch=m)
    _err(f'executor probe: the same, and a third process taking every message of both '
         f'topics (the recorder\'s minimum), {batch_duration:g} s')
    out['events_batch_recorded'] = measure_executor('events', batch_duration, batch=m,
                                                    listener=True)
    s, e = out['single'].get('cpu_percent_total'), out['events'].get('cpu_percent_total')
    out['cpu_ratio_single_over_events'] = _r(s / e, 2) if s and e else None
    rs, re_ = out['single'].get('rate_hz'), out['events'].get('rate_hz')
    out['rate_ratio_single_over_events'] = _r(rs / re_, 4) if rs and re_ else None
    f = out['events_future'].get('cpu_percent_total')
    out['cpu_ratio_events_over_events_future'] = _r(e / f, 2) if e and f else None
    out['note'] = ('standalone 1 kHz ping/pong probe (the nodes hard-wire the EventsExecutor '
                   'in ros_params.run_node, no switch): single and events spin with '
                   'spin_once(timeout_sec=0.1), events_future with '
                   'spin_until_future_complete(stop, timeout_sec=0.1)')
    return out


# ---------------------------------------------------------------------------------------
# realtime phases: ``eha run ... --json`` in a process of its own, beside its offline twin
@dataclass(frozen=True)
class RunPhase:
    """One realtime phase: what it shows, the ``--set`` values on config/eha.yaml, the
    further ``eha run`` arguments, and whether CPU hogs run beside it."""

    what: str
    sets: tuple[str, ...] = ()
    args: tuple[str, ...] = ()
    stress: bool = False

    @property
    def record(self) -> bool:
        return '--no-record' not in self.args


#: ``samples_per_message=1``: a message per sample, as before horizons (deadline and horizon
#: as the default, so only the transport differs)
M1 = ('eha_sim.samples_per_message=1',)
FIFO_PRIORITY = 50  #: ``fifo``: the SCHED_FIFO priority of the plant and controller processes
REALTIME_PHASES: dict[str, RunPhase] = {
    'm1': RunPhase('M = 1, horizons, no recorder', M1, ('--no-record',)),
    'm1_recorder': RunPhase('M = 1, horizons, recorder', M1),
    'default': RunPhase('the default (config/eha.yaml), no recorder', (), ('--no-record',)),
    'default_recorder': RunPhase('the default, recorder, case 1'),
    'default_recorder_case2': RunPhase('the default, recorder, case 2', (), ('--case', '2')),
    'default_stress': RunPhase('the default, recorder, stress-ng --cpu 2 beside it',
                               stress=True),
    'default_fifo': RunPhase(f'the default, recorder, SCHED_FIFO {FIFO_PRIORITY}', (),
                             ('--realtime-priority', str(FIFO_PRIORITY))),
    'default_one_process': RunPhase('the default in one process (eha_composed), no recorder',
                                    (), ('--one-process', '--no-record')),
    'emulator': RunPhase('the default, UDP driver + device emulator, no recorder', (),
                         ('--plant', 'emulator', '--no-record')),
}
#: the keys of every realtime phase's figures (``realtime_comparison`` has them side by side)
COMPARISON_KEYS = ('rms_e1_um', 'offline_rms_e1_um', 'rms_over_offline', 'published_pct',
                   'samples_uncovered', 'samples_buffered', 'watchdog_trips', 'rtt_p99_us',
                   'cpu_percent_total', 'first_sample_s', 'bag_complete')


def cpu_quota_cores() -> float | None:
    """The CPU throughput this process's cgroup allows (cgroup v2 ``cpu.max`` of its own
    group and its parents, v1 ``cpu.cfs_quota_us``), in cores; None without a quota (as under
    ``robot-class``, which sets one)."""
    best: float | None = None
    try:
        lines = Path('/proc/self/cgroup').read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        _hier, ctrls, rel = line.split(':', 2)
        if ctrls == '':
            base = Path('/sys/fs/cgroup')
            d = base / rel.lstrip('/')
            while True:
                try:
                    quota, period = (d / 'cpu.max').read_text().split()
                    if quota != 'max':
                        c = int(quota) / int(period)
                        best = c if best is None else min(best, c)
                except (OSError, ValueError):
                    pass
                if d == base or base not in d.parents:
                    break
                d = d.parent
        elif 'cpu' in ctrls.split(','):
            d = Path('/sys/fs/cgroup') / ctrls / rel.lstrip('/')
            with contextlib.suppress(OSError, ValueError):
                q = int((d / 'cpu.cfs_quota_us').read_text())
                per = int((d / 'cpu.cfs_period_us').read_text())
                if q > 0:
                    best = q / per if best is None else min(best, q / per)
    return best


def _stress_start(duration: float) -> tuple[list[subprocess.Popen[bytes]], str]:
    """Two CPU hogs for ``duration`` s: ``stress-ng --cpu 2`` when it is installed, else two
    Python busy loops (the same load shape)."""
    import shutil

    t = f'{math.ceil(duration)}s'
    if shutil.which('stress-ng'):
        p = subprocess.Popen(['stress-ng', '--cpu', '2', '--timeout', t, '--quiet'],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        return [p], 'stress-ng --cpu 2'
    code = f'import time\nend = time.monotonic() + {duration}\nwhile time.monotonic() < end: pass'
    procs = [subprocess.Popen([sys.executable, '-c', code], start_new_session=True)
             for _ in range(2)]
    return procs, 'two python busy loops (stress-ng not installed)'


def _eha_run(args: list[str], timeout: float) -> tuple[int, dict[str, Any], str]:
    """``eha run ARGS --json`` in its own process on a free domain: (exit code, its JSON,
    the end of its stderr)."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(_free_domain())
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    cmd = [sys.executable, '-m', 'eha_control.cli.main', 'run', *args, '--json']
    try:
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                           check=False)
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors='replace') if isinstance(exc.stderr, bytes) else ''
        return -1, {'status': 'bench timeout'}, err
    try:
        res = json.loads(r.stdout[r.stdout.index('{'):])
    except ValueError:
        res = {}
    return r.returncode, res, r.stderr


_twins: dict[str, dict[str, Any]] = {}


def offline_twin(args: list[str], duration: float) -> dict[str, Any]:
    """``offline.simulate`` with the parameters ``eha run ARGS`` resolves to (the same seed,
    case and loop timing): the RMS the live run is judged against.  Cached per parameters."""
    from eha_control.analysis import offline
    from eha_control.cli import run as eha_run

    plan = eha_run.resolve(eha_run.build_parser().parse_args([*args, '--duration',
                                                              f'{duration:g}']))
    key = json.dumps([plan.values, duration], sort_keys=True, default=str)
    if key not in _twins:
        r = offline.simulate(plan.values, duration, delay=plan.values['eha_sim']['command_delay'])
        _twins[key] = {'rms_e1_um': _r(r.metrics['rms_e1_m'] * 1e6, 3),
                       'stable': bool(r.metrics['stable']),
                       'samples_per_message': plan.timing.batch,
                       'command_delay': plan.values['eha_sim']['command_delay'],
                       'horizon': plan.timing.horizon}
    return _twins[key]


def measure_run(phase: RunPhase, duration: float, tmp: Path) -> dict[str, Any]:
    """One realtime phase (see ``REALTIME_PHASES``) and its offline twin."""
    args = ['--mode', 'realtime', '--duration', f'{duration:g}']
    for s in phase.sets:
        args += ['--set', s]
    args += list(phase.args)
    twin = offline_twin(args, duration)
    if phase.record:
        args += ['--bag', str(tmp / f'bag_{time.monotonic_ns()}')]
    hogs: list[subprocess.Popen[bytes]] = []
    stress = None
    if phase.stress:
        hogs, stress = _stress_start(duration + 30.0)
    try:
        rc, res, err = _eha_run(args, timeout=120.0 + 4.0 * duration)
    finally:
        _stop_procs(hogs)
    us = (lambda v: None if v is None else _r(v * 1e6, 1))
    rms = res.get('rms_e1_m')
    planned, published = res.get('samples_planned'), res.get('samples_published')
    lag = res.get('recorder_lag_s') or {}
    out: dict[str, Any] = {
        'what': phase.what,
        'status': res.get('status'),
        'exit_code': rc,
        'stable': res.get('stable'),
        'rms_e1_um': _r(rms * 1e6, 2) if isinstance(rms, float) else None,
        'offline_rms_e1_um': twin['rms_e1_um'],
        'rms_over_offline': (_r(rms * 1e6 / twin['rms_e1_um'], 3)
                             if isinstance(rms, float) and twin['rms_e1_um'] else None),
        'samples_per_message': res.get('samples_per_message'),
        'command_delay': res.get('delay'),
        'horizon': res.get('horizon'),
        'samples_planned': planned,
        'samples_published': published,
        'published_pct': (_r(100.0 * published / planned, 3)
                          if isinstance(planned, int) and isinstance(published, int) and planned
                          else None),
        **{k: res.get(k) for k in ('samples_fresh', 'samples_buffered', 'samples_uncovered',
                                   'samples_idle', 'samples_safe', 'watchdog_trips',
                                   'late_commands', 'late_wakeups', 'stroke_contacts')},
        'max_wakeup_lateness_us': us(res.get('max_wakeup_lateness_s')),
        'loop_rate_hz': _r(res.get('rate_hz')),
        'rtt_p50_us': us(res.get('rtt_p50_s')),
        'rtt_p99_us': us(res.get('rtt_p99_s')),
        'rtt_max_us': us(res.get('rtt_max_s')),
        'first_sample_s': _r(res.get('first_sample_s'), 3),
        'cpu_percent': {n: _r(v, 1) for n, v in (res.get('cpu_percent') or {}).items()},
        'cpu_percent_total': _r(res.get('cpu_percent_total'), 1),
        'recorder': phase.record,
        'bag_complete': res.get('bag_complete') if phase.record else None,
        'missing_by_topic': res.get('missing_by_topic') if phase.record else None,
        'recorder_lag_p99_ms': (_r(lag['p99'] * 1e3, 2) if isinstance(lag, dict)
                                and isinstance(lag.get('p99'), float) else None),
        'realtime_priority': res.get('realtime_priority', 0),
        'realtime_priority_applied': res.get('realtime_priority_applied'),
    }
    if stress:
        out['stress'] = stress
    _phase_health(out, res, err)
    return out


def measure_lockstep(duration: float, one_process: bool = False) -> dict[str, Any]:
    rc, res, err = _eha_run(['--mode', 'lockstep', '--duration', f'{duration:g}',
                             '--no-record', *(['--one-process'] if one_process else [])],
                            timeout=120.0 + 20.0 * duration)
    cpu = {n: _r(v, 1) for n, v in (res.get('cpu_percent') or {}).items()}
    out = {
        'status': res.get('status'),
        'exit_code': rc,
        'samples': res.get('samples_published'),
        'lockstep_samples_per_s': _r(res.get('rate_hz'), 1),
        'cpu_percent': cpu,
        'one_process': one_process,
    }
    _phase_health(out, res, err)
    return out


def _start_nodes(specs: list[Any], params_file: Path,
                 procs: list[subprocess.Popen[bytes]]) -> None:
    """Start node processes directly (no ``eha run``) on a free domain, this host only,
    output discarded; appended to ``procs`` as they start (so the caller stops them all)."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(_free_domain())
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    for spec in specs:
        procs.append(subprocess.Popen(spec.command(params_file), env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))


def measure_lockstep_nodes_only(duration: float, one_process: bool,
                                tmp: Path) -> dict[str, Any]:
    """The loop's own lockstep throughput: the node processes (three, or ``eha_composed``)
    started directly with the packaged params, no monitor and no ``eha run``; the sim's
    summary gives samples per second."""
    from eha_control import params as P
    from eha_control.cli.bringup import ProcessSpec

    summary = tmp / f'lockstep_{time.monotonic_ns()}.json'
    pf = str(P.config_path('eha.yaml'))
    sim_args = ['-p', 'eha_sim:use_sim_time:=true', '-p', f'eha_sim:duration:={duration!r}',
                '-p', f'eha_sim:summary_file:={summary}']
    if one_process:
        specs = [ProcessSpec('eha_composed', 'eha_composed', 'eha_sim.ros.composed',
                             ['-p', 'use_sim_time:=true', *sim_args])]
    else:
        specs = [ProcessSpec(n, exe, mod, ['-p', 'use_sim_time:=true'])
                 for n, exe, mod in (('eha_controller', 'eha_controller_node',
                                      'eha_control.ros.controller_node'),
                                     ('eha_reference', 'eha_reference_node',
                                      'eha_control.ros.reference_node'))]
        specs.append(ProcessSpec('eha_sim', 'eha_sim_node', 'eha_sim.ros.sim_node',
                                 ['-p', 'use_sim_time:=true', *sim_args]))
    procs: list[subprocess.Popen[bytes]] = []
    deadline = time.monotonic() + 30.0 + 10.0 * duration
    try:
        _start_nodes(specs, Path(pf), procs)
        while time.monotonic() < deadline and not summary.exists():
            if any(p.poll() is not None for p in procs):
                break
            time.sleep(0.05)
    finally:
        _stop_procs(procs)
    try:
        res = json.loads(summary.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {'status': 'failed', 'lockstep_samples_per_s': None,
                'exit_codes': [p.returncode for p in procs]}
    return {'status': 'complete' if res.get('done') else 'incomplete',
            'samples': res.get('samples'),
            'lockstep_samples_per_s': _r(res.get('rate_hz'), 1),
            'processes': len(specs)}


def _phase_health(out: dict[str, Any], res: dict[str, Any], err: str) -> None:
    """A node that did not exit cleanly does not void a complete run's figures: its exit
    code is reported (``node_exit_codes``) with the end of ``eha run``'s stderr."""
    codes = res.get('exit_codes') or {}
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        out['node_exit_codes'] = bad
    if out['exit_code'] != 0:
        out['stderr_tail'] = err.strip().splitlines()[-8:]
        _err(f"eha run ({out['status']}): exit {out['exit_code']}"
             + (f', nodes {bad}' if bad else ''))


# ---------------------------------------------------------------------------------------
def merge_runs(runs: list[Any]) -> Any:
    """Median of every number over the runs (dicts merged key by key; others: the first)."""
    first = runs[0]
    if isinstance(first, dict):
        return {k: merge_runs([r.get(k) for r in runs if isinstance(r, dict)])
                for k in first}
    nums = [r for r in runs if isinstance(r, (int, float)) and not isinstance(r, bool)
            and math.isfinite(r)]
    if nums and isinstance(first, (int, float)) and not isinstance(first, bool):
        m = statistics.median(nums)
        return m if isinstance(first, float) or m != int(m) else int(m)
    if isinstance(first, str) and any(r != first for r in runs):
        return '/'.join(str(r) for r in runs)  # e.g. 'complete/timeout'
    return first


def _targets(r: dict[str, Any]) -> dict[str, Any]:
    """The targets of the live loop (issue #12) and of the earlier rounds, True/False/None
    (None: the phase was not run).  CPU is judged in cores of the machine measured: under a
    CPU quota (``robot-class``) ``cpu_percent_total_scaled`` is the figure."""
    def ok(v: Any, test: Any) -> bool | None:
        return None if v is None else bool(test(v))

    def ph(name: str) -> dict[str, Any]:
        return r.get(name) or {}

    out: dict[str, Any] = {}
    for name in ('default_recorder', 'default_recorder_case2'):
        p = ph(name)
        out[f'{name}_rms_le_2x_offline'] = ok(p.get('rms_over_offline'), lambda v: v <= 2.0)
        out[f'{name}_published_ge_99.5pct'] = ok(p.get('published_pct'), lambda v: v >= 99.5)
        out[f'{name}_0_uncovered'] = ok(p.get('samples_uncovered'), lambda v: v == 0)
        out[f'{name}_cpu_le_100pct'] = ok(p.get('cpu_percent_total_scaled'),
                                          lambda v: v <= 100.0)
    out['m1_recorder_rms_le_5x_offline'] = ok(ph('m1_recorder').get('rms_over_offline'),
                                              lambda v: v <= 5.0)
    st = ph('default_stress')
    out['stress_stable_rms_le_10x_offline'] = (
        None if not st else bool(st.get('stable')) and ok(st.get('rms_over_offline'),
                                                          lambda v: v <= 10.0) is True)
    out['first_sample_le_2s'] = ok(ph('default_recorder').get('first_sample_s'),
                                   lambda v: v <= 2.0)
    lags = [p.get('recorder_lag_p99_ms') for p in map(ph, REALTIME_PHASES) if p.get('recorder')]
    out['recorder_lag_p99_le_50ms'] = (None if not lags or None in lags
                                       else all(v <= 50.0 for v in lags))
    bags = [p.get('bag_complete') for p in map(ph, REALTIME_PHASES) if p.get('recorder')]
    out['every_bag_complete'] = None if not bags or None in bags else all(bags)
    out['emulator_rms_le_20um'] = ok(ph('emulator').get('rms_e1_um'), lambda v: v <= 20.0)
    out['lockstep_ge_5000'] = ok(r.get('lockstep_samples_per_s'), lambda v: v >= 5000)
    out['lockstep_nodes_only_ge_5000'] = ok(r.get('lockstep_nodes_only_samples_per_s'),
                                            lambda v: v >= 5000)
    out['controller_step_le_3us'] = ok(r.get('controller_step_us'), lambda v: v <= 3)
    out['offline_ge_50x'] = ok(r.get('offline_realtime_factor'), lambda v: v >= 50)
    return out


_PHASES = ('pure', 'executors', *REALTIME_PHASES, 'lockstep', 'lockstep_one_process',
           'lockstep_nodes_only')
_ROS_PHASES = _PHASES[1:]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='eha bench', description='measure the loop against its '
                                 'limits (realtime, lockstep, pure steps, executors); one JSON')
    ap.add_argument('--duration', type=float, default=10.0, metavar='S',
                    help='length of each realtime phase [s] (default 10); lockstep runs the '
                    'same simulated time, the executor probes min(S, 2) (the floor at the '
                    "default's message rate: S)")
    ap.add_argument('--stress-duration', type=float, default=30.0, metavar='S',
                    help='length of the default_stress phase [s] (default 30)')
    ap.add_argument('--runs', type=int, default=1, metavar='N',
                    help='repeat every phase N times and report medians (default 1)')
    ap.add_argument('--json', action='store_true', help='the JSON object on one line '
                    '(without it: the same object, indented)')
    ap.add_argument('--no-ros', action='store_true', help='only the pure (in-process) figures')
    ap.add_argument('--skip', action='append', default=[], metavar='PHASE',
                    choices=_PHASES, help='leave a phase out (repeatable): '
                    + ', '.join(_PHASES))
    ap.add_argument('--only', action='append', default=[], metavar='PHASE', choices=_PHASES,
                    help='run only these phases (repeatable)')
    return ap


def _one_run(opts: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    r: dict[str, Any] = {}
    skip = set(opts.skip)
    if opts.only:
        skip |= set(_PHASES) - set(opts.only)
    if opts.no_ros:
        skip |= set(_ROS_PHASES)
    if 'pure' not in skip:
        _err(f'pure: controller step, plant step, offline 2 s ({PURE_PROCESSES} processes)')
        r.update(measure_pure_processes())
    if 'executors' not in skip:
        r['executors'] = measure_executors(min(opts.duration, 2.0), opts.duration)
    quota = cpu_quota_cores()
    scale = (os.cpu_count() or 1) / quota if quota else 1.0
    for name, phase in REALTIME_PHASES.items():
        if name in skip:
            continue
        d = opts.stress_duration if phase.stress else opts.duration
        _err(f'{name}: {phase.what}: {d:g} s')
        res = r[name] = measure_run(phase, d, tmp)
        total = res.get('cpu_percent_total')
        res['cpu_percent_total_scaled'] = _r(total * scale, 1) if total is not None else None
    if 'lockstep' not in skip:
        _err(f'lockstep: {opts.duration:g} simulated s')
        ls = measure_lockstep(opts.duration)
        r['lockstep'] = ls
        r['lockstep_samples_per_s'] = ls['lockstep_samples_per_s']
    if 'lockstep_one_process' not in skip:
        _err(f'lockstep, one process (eha_composed): {opts.duration:g} simulated s')
        ls = measure_lockstep(opts.duration, one_process=True)
        r['lockstep_one_process'] = ls
        r['lockstep_samples_per_s_one_process'] = ls['lockstep_samples_per_s']
    if 'lockstep_nodes_only' not in skip:
        _err(f'lockstep, the nodes alone (no monitor), three processes and one: '
             f'{opts.duration:g} simulated s each')
        three = measure_lockstep_nodes_only(opts.duration, False, tmp)
        one = measure_lockstep_nodes_only(opts.duration, True, tmp)
        r['lockstep_nodes_only'] = {'three_processes': three, 'one_process': one}
        r['lockstep_nodes_only_samples_per_s'] = three['lockstep_samples_per_s']
        r['lockstep_nodes_only_samples_per_s_one_process'] = one['lockstep_samples_per_s']
    return r


def main(argv: list[str] | None = None) -> int:
    if argv and argv[0] == '--probe':
        return _probe_main(argv[1:])
    opts = build_parser().parse_args(argv)
    if not (opts.duration > 0 and math.isfinite(opts.duration)):
        _err(f'--duration must be > 0 s, got {opts.duration}')
        return 2
    if not (opts.stress_duration > 0 and math.isfinite(opts.stress_duration)):
        _err(f'--stress-duration must be > 0 s, got {opts.stress_duration}')
        return 2
    if opts.runs < 1:
        _err(f'--runs must be >= 1, got {opts.runs}')
        return 2
    t0 = time.monotonic()
    result: dict[str, Any] = {'machine': machine(), 'duration_s': opts.duration,
                              'runs': opts.runs}
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix='eha_bench_') as d:
        for i in range(opts.runs):
            if opts.runs > 1:
                _err(f'run {i + 1} of {opts.runs}')
            runs.append(_one_run(opts, Path(d)))
    result.update(merge_runs(runs))
    result['targets'] = _targets(result)
    result['realtime_comparison'] = {
        n: {k: result[n].get(k) for k in (*COMPARISON_KEYS, 'cpu_percent_total_scaled')}
        for n in REALTIME_PHASES if isinstance(result.get(n), dict)}
    result['machine']['load_average_at_end'] = [round(v, 2) for v in os.getloadavg()]
    result['bench_wall_s'] = round(time.monotonic() - t0, 1)
    if opts.runs > 1:
        result['per_run'] = runs
    print(json.dumps(result, indent=None if opts.json else 1))
    phases = {n: result[n] for n in _ROS_PHASES[1:] if n in result}
    if 'lockstep_nodes_only' in phases:
        for sub, res in phases.pop('lockstep_nodes_only').items():
            phases[f'lockstep_nodes_only.{sub}'] = res
    failed = [n for n, res in phases.items() if res.get('status') != 'complete']
    if failed:
        _err(f'phase(s) failed: {", ".join(failed)}')
        return 1
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
