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
* ``realtime`` and ``realtime_recorder``: ``eha run --mode realtime`` (``bringup.main``
  in-process) without and with the recorder: ``loop_rate_hz`` (sim summary), the sim's
  publish periods (``period_*_us``, from the receive times of ``sim/ground_truth`` in the
  monitor, which the sim publishes right after ``joint_states`` in the same tick), RTT
  percentiles and lost commands (sim summary), CPU per node (``/proc``, % of one core);
* ``realtime_one_process``: the ``realtime`` phase with ``eha run --one-process`` (the three
  nodes in one ``eha_composed`` process, one executor); ``cpu_percent_total`` is that
  process's CPU;
* ``realtime_fifo``: the ``realtime`` phase with ``--realtime-priority 50`` (SCHED_FIFO for the
  plant and controller processes; ``sim_realtime_priority_applied`` says whether the OS
  allowed it);
* ``realtime_delay2`` and ``realtime_delay2_fifo``: the ``realtime`` phase with ``--delay 2``
  (``command_delay`` and ``delay_comp`` 2: two periods for each command to arrive), without
  and with SCHED_FIFO 50;
* ``realtime_nodes_only``: the three node processes started directly with the packaged
  params, no ``eha run`` and no monitor (so nobody subscribes to ``sim/ground_truth`` or
  ``controller_state``): CPU per node from ``NODES_ONLY_SETTLE_S`` after the processes
  start (start-up left out) to the end of a run of ``duration`` + that (``cpu_window_s``);
  rate, lost commands and RTT of the whole run from the sim's summary;
* ``realtime_comparison``: rate, lost commands, RTT, CPU and RMS e1 of every realtime phase
  side by side;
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
    from eha_control.cli.bringup import bound_udp_ports

    bound = bound_udp_ports()
    doms = list(_domains())
    start = os.getpid() % len(doms)
    order = doms[start:] + doms[:start]
    for d in order:
        base = 7400 + 250 * d
        if d not in _used_domains and not any(p in bound for p in range(base, base + 250)):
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
    }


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
    from eha_control.core.baselines import make_controller
    from eha_control.analysis.offline import simulate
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
def _probe_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog='eha bench --probe')
    ap.add_argument('role', choices=('ping', 'pong'))
    ap.add_argument('--executor', choices=_EXECUTORS, required=True)
    ap.add_argument('--duration', type=float, default=2.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    opts = ap.parse_args(argv)

    import gc

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future
    from sensor_msgs.msg import JointState

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f'eha_bench_{opts.role}')
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    done = Future()
    out: dict[str, Any] = {'role': opts.role, 'executor': opts.executor}
    mono = time.monotonic_ns
    if opts.role == 'pong':
        pub = node.create_publisher(JointState, 'bench_pong', qos)
        st = {'n': 0, 'c0': 0.0, 'w0': 0, 'last': 0}

        def on_ping(msg: Any) -> None:
            pub.publish(msg)
            st['n'] += 1
            if st['n'] == 1:
                st['c0'], st['w0'] = time.process_time(), mono()
            st['last'] = mono()
            if msg.name and msg.name[0] == 'stop':
                out['cpu_percent'] = (100.0 * (time.process_time() - st['c0'])
                                      / max(1e-9, (mono() - st['w0']) * 1e-9))
                out['received'] = st['n']
                done.set_result(True)

        node.create_subscription(JointState, 'bench_ping', on_ping, qos)
    else:
        pub = node.create_publisher(JointState, 'bench_ping', qos)
        msg = JointState()
        msg.name = ['eha_joint']
        msg.position, msg.velocity, msg.effort = [0.0], [0.0], [0.0]
        n_target = int(round(opts.duration * opts.rate))
        sent: dict[int, int] = {}
        rtts: list[int] = []
        st = {'k': 0, 'started': False, 'c0': 0.0, 'w0': 0, 'w1': 0, 'since': None}

        def on_pong(m: Any) -> None:
            k = int(m.position[0])
            t = sent.pop(k, None)
            if t is not None:
                rtts.append(mono() - t)

        def tick() -> None:
            if not st['started']:
                if pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1:
                    st['since'] = None
                    return
                now = time.monotonic()
                if st['since'] is None:
                    st['since'] = now
                if now - st['since'] < 0.3:  # let the other side's matching settle
                    return
                st['started'] = True
                st['c0'], st['w0'] = time.process_time(), mono()
            k = st['k']
            if k >= n_target:
                if not st['w1']:
                    st['w1'] = mono()
                    st['c1'] = time.process_time()
                    msg.name = ['stop']
                    msg.position = [-1.0]
                    pub.publish(msg)
                    st['stop_at'] = time.monotonic()
                elif time.monotonic() - st['stop_at'] > 0.2 and not done.done():
                    done.set_result(True)
                return
            msg.position = [float(k)]
            sent[k] = mono()
            pub.publish(msg)
            st['k'] = k + 1

        sub = node.create_subscription(JointState, 'bench_pong', on_pong, qos)
        node.create_timer(1.0 / opts.rate, tick)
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
                ex.spin_once(timeout_sec=0.1)  # the loop the nodes use (ros_params.run_node)
    finally:
        if opts.role == 'ping' and st.get('w1'):
            wall = (st['w1'] - st['w0']) * 1e-9
            out['sent'] = st['k']
            out['rate_hz'] = (st['k'] - 1) / wall if wall > 0 else None
            out['cpu_percent'] = 100.0 * (st['c1'] - st['c0']) / wall if wall > 0 else None
            out['returned'] = len(rtts)
            p = _percentiles_us(rtts)
            out['rtt_p50_us'], out['rtt_p99_us'] = p['p50'], p['p99']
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


def measure_executor(kind: str, duration: float) -> dict[str, Any]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(_free_domain())
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    cmd = [sys.executable, '-m', _PROBE_MODULE, '--probe']
    procs: list[subprocess.Popen[bytes]] = []
    try:
        pong = subprocess.Popen([*cmd, 'pong', '--executor', kind, '--duration', str(duration)],
                                env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        procs.append(pong)
        ping = subprocess.Popen([*cmd, 'ping', '--executor', kind, '--duration', str(duration)],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        procs.append(ping)
        timeout = duration + 40.0
        out_ping, _ = ping.communicate(timeout=timeout)
        out_pong, _ = pong.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        return {'error': 'timed out'}
    finally:
        _stop_procs(procs)
    try:
        a = json.loads(out_ping.decode().strip().splitlines()[-1])
        b = json.loads(out_pong.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {'error': 'no result from the probe processes'}
    cpu = [a.get('cpu_percent'), b.get('cpu_percent')]
    return {
        'rate_hz': _r(a.get('rate_hz')),
        'rtt_p50_us': _r(a.get('rtt_p50_us'), 1),
        'rtt_p99_us': _r(a.get('rtt_p99_us'), 1),
        'returned': a.get('returned'),
        'sent': a.get('sent'),
        'cpu_percent': {'ping': _r(cpu[0], 1), 'pong': _r(cpu[1], 1)},
        'cpu_percent_total': _r(sum(c for c in cpu if c is not None), 1)
        if all(c is not None for c in cpu) else None,
    }


def measure_executors(duration: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind in _EXECUTORS:
        _err(f'executor probe: {kind}, {duration:g} s at 1 kHz')
        out[kind] = measure_executor(kind, duration)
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
# eha run phases (bringup.main in-process; its Monitor also records receive times)
def _period_monitor_class() -> Any:
    from eha_control.cli import run as bringup

    class PeriodMonitor(bringup.Monitor):
        """bringup's monitor, also keeping the receive time of every new ground-truth sample
        (the sim publishes it right after joint_states in the same tick)."""

        recv_ns: list[int]

        def _on_truth(self, msg: Any) -> None:
            # whatever form the message takes (raw CDR or a message): a new sample is one
            # that bumps the monitor's distinct-sample count
            now = time.monotonic_ns()
            n = getattr(self, 'truth_count', 0)
            super()._on_truth(msg)
            if getattr(self, 'truth_count', n + 1) > n:
                self.recv_ns.append(now)

    return PeriodMonitor


def run_bringup(args: list[str], domain: int) -> tuple[int, dict[str, Any], list[int], str]:
    """``eha run ARGS --json`` in this process; (exit code, result, receive times, stderr)."""
    from eha_control.cli import run as bringup

    cls = _period_monitor_class()
    recv: list[int] = []

    def factory(*a: Any, **k: Any) -> Any:
        m = cls.__new__(cls)
        m.recv_ns = recv
        m.__init__(*a, **k)
        return m

    saved = bringup.Monitor, os.environ.get('ROS_DOMAIN_ID')
    # real files: the EventsExecutor calls faulthandler.enable(), which needs a fileno
    out = tempfile.TemporaryFile('w+', encoding='utf-8')
    err = tempfile.TemporaryFile('w+', encoding='utf-8')
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    bringup.Monitor = factory  # type: ignore[assignment, misc]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = bringup.main([*args, '--json'])
    finally:
        bringup.Monitor = saved[0]  # type: ignore[misc]
        if saved[1] is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = saved[1]
    out.seek(0)
    err.seek(0)
    text, err_text = out.read(), err.read()
    out.close()
    err.close()
    try:
        result = json.loads(text[text.index('{'):])
    except ValueError:
        result = {}
    return rc, result, recv, err_text


_LOOP_NODES = ('eha_sim', 'eha_controller', 'eha_reference')


def measure_realtime(duration: float, record: bool, tmp: Path, one_process: bool = False,
                     priority: int = 0, delay: int | None = None) -> dict[str, Any]:
    args = ['--mode', 'realtime', '--duration', f'{duration:g}']
    args += ['--delay', str(delay)] if delay is not None else []
    args += ['--one-process'] if one_process else []
    args += ['--realtime-priority', str(priority)] if priority else []
    bag = tmp / f'bag_{time.monotonic_ns()}'
    args += ['--bag', str(bag)] if record else ['--no-record']
    rc, res, recv, err = run_bringup(args, _free_domain())
    import numpy as np

    periods = np.diff(np.asarray(recv, dtype=np.int64)).tolist() if len(recv) > 1 else []
    p = _percentiles_us(periods)
    cpu = {n: _r(v, 1) for n, v in (res.get('cpu_percent') or {}).items()}
    loop = [cpu.get(n) for n in (('eha_composed',) if one_process else _LOOP_NODES)]
    us = (lambda v: None if v is None else round(v * 1e6, 1))  # noqa: E731
    out = {
        'status': res.get('status'),
        'exit_code': rc,
        'samples': res.get('sim_samples'),
        'loop_rate_hz': _r(res.get('rate_hz')),
        'period_p50_us': _r(p['p50'], 1),
        'period_p99_us': _r(p['p99'], 1),
        'period_max_us': _r(p['max'], 1),
        'periods_measured': len(periods),
        'rtt_p50_us': us(res.get('rtt_p50_s')),
        'rtt_p99_us': us(res.get('rtt_p99_s')),
        'rtt_max_us': us(res.get('rtt_max_s')),
        'lost_commands': res.get('lost_commands'),
        'missed_samples': res.get('missed_samples'),
        'cpu_percent': cpu,
        'cpu_percent_total': _r(sum(loop), 1) if all(v is not None for v in loop) else None,
        'recorder': record,
        'one_process': one_process,
        'realtime_priority': res.get('realtime_priority', 0),
        'command_delay': res.get('delay'),
        'rms_e1_um': _r(res['rms_e1_m'] * 1e6, 2) if isinstance(res.get('rms_e1_m'), float)
        else None,
        #: the priority the sim's process runs at (0: normal; the node warns if refused)
        'sim_realtime_priority_applied': res.get('sim_realtime_priority_applied'),
    }
    _phase_health(out, res, err)
    return out


def measure_lockstep(duration: float, one_process: bool = False) -> dict[str, Any]:
    rc, res, _, err = run_bringup(['--mode', 'lockstep', '--duration', f'{duration:g}',
                                   '--no-record', *(['--one-process'] if one_process else [])],
                                  _free_domain())
    cpu = {n: _r(v, 1) for n, v in (res.get('cpu_percent') or {}).items()}
    out = {
        'status': res.get('status'),
        'exit_code': rc,
        'samples': res.get('sim_samples'),
        'lockstep_samples_per_s': _r(res.get('rate_hz'), 1),
        'cpu_percent': cpu,
        'one_process': one_process,
    }
    _phase_health(out, res, err)
    return out


NODES_ONLY_SETTLE_S = 4.0  #: realtime_nodes_only: start-up left out of the CPU window [s]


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


def measure_realtime_nodes_only(duration: float, tmp: Path) -> dict[str, Any]:
    """The three node processes alone in realtime (see the module doc)."""
    from eha_control import params as P
    from eha_control.cli.bringup import ProcessSpec

    summary = tmp / f'realtime_{time.monotonic_ns()}.json'
    pf = Path(P.config_path('eha.yaml'))
    total = duration + NODES_ONLY_SETTLE_S
    specs = [ProcessSpec(n, exe, mod, []) for n, exe, mod in (
        ('eha_controller', 'eha_controller_node', 'eha_control.ros.controller_node'),
        ('eha_reference', 'eha_reference_node', 'eha_control.ros.reference_node'))]
    specs.append(ProcessSpec('eha_sim', 'eha_sim_node', 'eha_sim.ros.sim_node',
                             ['-p', f'eha_sim:duration:={total!r}',
                              '-p', f'eha_sim:summary_file:={summary}']))
    procs: list[subprocess.Popen[bytes]] = []
    cpu0: list[float] = []
    cpu1: list[float] = []
    window = 0.0
    deadline = time.monotonic() + 60.0 + 2.0 * total
    try:
        _start_nodes(specs, pf, procs)
        t_start = time.monotonic()
        while time.monotonic() < t_start + NODES_ONLY_SETTLE_S and not summary.exists():
            time.sleep(0.05)
        cpu0, t0 = [cpu_seconds(p.pid) for p in procs], time.monotonic()
        while time.monotonic() < deadline and not summary.exists():
            if any(p.poll() is not None for p in procs):
                break
            time.sleep(0.02)
        cpu1, window = [cpu_seconds(p.pid) for p in procs], time.monotonic() - t0
    except OSError:  # a process gone before its CPU time was read
        pass
    finally:
        _stop_procs(procs)
    try:
        res = json.loads(summary.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {'status': 'failed', 'exit_codes': [p.returncode for p in procs]}
    # the sim must have been running over the whole window (it starts once it is up)
    running = bool(cpu1) and res.get('wall_s') is not None and res['wall_s'] >= window - 0.1
    cpu = ({s.name: _r(100.0 * (b - a) / window, 1) for s, a, b in zip(specs, cpu0, cpu1)}
           if running and window > 0.0 else {})
    return {
        'status': 'complete' if res.get('done') and running else 'incomplete',
        'samples': res.get('samples'),
        'loop_rate_hz': _r(res.get('rate_hz'), 3),
        'rtt_p50_us': None if res.get('rtt_p50_s') is None else _r(res['rtt_p50_s'] * 1e6, 1),
        'rtt_p99_us': None if res.get('rtt_p99_s') is None else _r(res['rtt_p99_s'] * 1e6, 1),
        'lost_commands': res.get('lost_commands'),
        'missed_samples': res.get('missed_samples'),
        'cpu_window_s': _r(window, 3),
        'cpu_percent': cpu,
        'cpu_percent_total': _r(sum(cpu.values()), 1) if cpu else None,
    }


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
    """The issue's targets on the default loop (``realtime``: three processes, delay 1,
    normal scheduling); ``realtime_comparison`` has every realtime phase side by side."""
    rt = r.get('realtime') or {}

    def ok(v: Any, test: Any) -> bool | None:
        return None if v is None else bool(test(v))

    return {
        'realtime_1000hz_0.1pct': ok(rt.get('loop_rate_hz'), lambda v: abs(v - 1000) <= 1.0),
        'realtime_0_lost': ok(rt.get('lost_commands'), lambda v: v == 0),
        'rtt_p99_le_400us': ok(rt.get('rtt_p99_us'), lambda v: v <= 400),
        'three_nodes_le_60pct': ok(rt.get('cpu_percent_total'), lambda v: v <= 60),
        'lockstep_ge_5000': ok(r.get('lockstep_samples_per_s'), lambda v: v >= 5000),
        'lockstep_one_process_ge_5000': ok(r.get('lockstep_samples_per_s_one_process'),
                                           lambda v: v >= 5000),
        'lockstep_nodes_only_ge_5000': ok(r.get('lockstep_nodes_only_samples_per_s'),
                                          lambda v: v >= 5000),
        'lockstep_nodes_only_one_process_ge_5000': ok(
            r.get('lockstep_nodes_only_samples_per_s_one_process'), lambda v: v >= 5000),
        'controller_step_le_3us': ok(r.get('controller_step_us'), lambda v: v <= 3),
        'offline_ge_50x': ok(r.get('offline_realtime_factor'), lambda v: v >= 50),
    }


_PHASES = ('pure', 'executors', 'realtime', 'realtime_recorder', 'realtime_one_process',
           'realtime_fifo', 'realtime_delay2', 'realtime_delay2_fifo', 'realtime_nodes_only',
           'lockstep', 'lockstep_one_process', 'lockstep_nodes_only')
#: ``realtime_fifo``: the SCHED_FIFO priority of the plant and controller processes
FIFO_PRIORITY = 50
_ROS_PHASES = _PHASES[1:]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='eha bench', description='measure the loop against its '
                                 'limits (realtime, lockstep, pure steps, executors); one JSON')
    ap.add_argument('--duration', type=float, default=5.0, metavar='S',
                    help='length of each realtime phase [s] (default 5); lockstep runs the '
                    'same simulated time, the executor probe min(S, 2)')
    ap.add_argument('--runs', type=int, default=1, metavar='N',
                    help='repeat every phase N times and report medians (default 1)')
    ap.add_argument('--json', action='store_true', help='the JSON object on one line '
                    '(without it: the same object, indented)')
    ap.add_argument('--no-ros', action='store_true', help='only the pure (in-process) figures')
    ap.add_argument('--skip', action='append', default=[], metavar='PHASE',
                    choices=_PHASES, help='leave a phase out (repeatable): '
                    + ', '.join(_PHASES))
    return ap


def _one_run(opts: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    r: dict[str, Any] = {}
    skip = set(opts.skip)
    if opts.no_ros:
        skip |= set(_ROS_PHASES)
    if 'pure' not in skip:
        _err(f'pure: controller step, plant step, offline 2 s ({PURE_PROCESSES} processes)')
        r.update(measure_pure_processes())
    if 'executors' not in skip:
        r['executors'] = measure_executors(min(opts.duration, 2.0))
    if 'realtime' not in skip:
        _err(f'realtime, no recorder: {opts.duration:g} s')
        r['realtime'] = measure_realtime(opts.duration, False, tmp)
    if 'realtime_recorder' not in skip:
        _err(f'realtime with the recorder: {opts.duration:g} s')
        r['realtime_recorder'] = measure_realtime(opts.duration, True, tmp)
    if 'realtime_one_process' not in skip:
        _err(f'realtime, one process (eha_composed), no recorder: {opts.duration:g} s')
        r['realtime_one_process'] = measure_realtime(opts.duration, False, tmp,
                                                     one_process=True)
    if 'realtime_fifo' not in skip:
        _err(f'realtime, three processes, SCHED_FIFO {FIFO_PRIORITY}: {opts.duration:g} s')
        r['realtime_fifo'] = measure_realtime(opts.duration, False, tmp,
                                              priority=FIFO_PRIORITY)
    for name, prio in (('realtime_delay2', 0), ('realtime_delay2_fifo', FIFO_PRIORITY)):
        if name not in skip:
            _err(f'realtime, three processes, command delay 2 (delay_comp 2)'
                 f'{f", SCHED_FIFO {prio}" if prio else ""}: {opts.duration:g} s')
            r[name] = measure_realtime(opts.duration, False, tmp, priority=prio, delay=2)
    if 'realtime_nodes_only' not in skip:
        _err(f'realtime, the three nodes alone (no eha run, no monitor): {opts.duration:g} s '
             f'(+ {NODES_ONLY_SETTLE_S:g} s start-up)')
        r['realtime_nodes_only'] = measure_realtime_nodes_only(opts.duration, tmp)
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
    keys = ('loop_rate_hz', 'lost_commands', 'missed_samples', 'rtt_p50_us', 'rtt_p99_us',
            'cpu_percent_total', 'rms_e1_um')
    result['realtime_comparison'] = {
        n: {k: result[n].get(k) for k in keys} for n in _PHASES
        if n.startswith('realtime') and isinstance(result.get(n), dict)}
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
