"""``eha run`` — one-command bring-up of the sim, controller and reference nodes.

Starts every node as its own process, the way ``ros2 run`` would (the console script if it
is on PATH, else ``python -m <module>``), with
``--ros-args --params-file FILE -p <node>:<param>:=<value> ...`` (node-qualified, so a
``--set`` beats the file's section), watches the run with an in-process monitor node
(``sim/ground_truth`` + ``controller_state``), prints progress on stderr, stops the nodes at
the end (SIGINT, then SIGTERM, then SIGKILL) and prints the metrics (``--json``: the same
keys as ``eha sim --json`` plus ``rate_hz``, ``lost_commands``, ``rtt_p50_s``, ``rtt_p99_s``,
measured at the sim node and read from its summary file).

The processes are a list of ``ProcessSpec`` (``process_specs``): adding a fourth one (the
recorder) is one more entry.  Exit codes: 0 run complete and every node exited cleanly; 1 a
node failed, or the run did not complete; 2 bad usage or bad parameters; 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eha_control import params as P
from eha_control.node_params import REALTIME_PRIORITY

__all__ = ['Monitor', 'ProcessSpec', 'build_parser', 'choose_domain_id', 'main',
           'process_specs', 'ros_arg']

#: the plant side: when it dies the run cannot go on (its end is still waited for)
PLANT_PROCESSES = frozenset({'eha_sim', 'eha_emulator', 'eha_composed'})
#: ``--one-process``: the process that holds the sim, controller and reference nodes
COMPOSED_PROCESS = 'eha_composed'
_STOP_SIGNALS = ((signal.SIGINT, 10.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0))


@dataclass
class ProcessSpec:
    """One process of the bring-up."""

    name: str  #: ROS node name (and params-file section)
    executable: str  #: console script (``ros2 run eha_joint <executable>``)
    module: str  #: ``python -m`` fallback
    ros_args: list[str] = field(default_factory=list)  #: after ``--params-file FILE``
    subscribes_ground_truth: bool = False  #: the sim waits for it before sample 0
    ros: bool = True  #: False: not a ROS node (the emulator): ``--params FILE`` + ros_args

    def command(self, params_file: Path) -> list[str]:
        """The console script installed with this interpreter (else the one on PATH), else
        ``python -m``: the way ``ros2 run`` would start it."""
        here = Path(sys.executable).parent / self.executable
        exe = str(here) if here.is_file() and os.access(here, os.X_OK) else shutil.which(
            self.executable)
        head = [exe] if exe else [sys.executable, '-m', self.module]
        if not self.ros:
            return [*head, '--params', str(params_file), *self.ros_args]
        return [*head, '--ros-args', '--params-file', str(params_file), *self.ros_args]


#: node-local parameters that ``eha run`` sets on its own: ``--set`` refuses them
_RUN_OWNED = {
    'eha_sim.duration': 'use --duration',
    'eha_sim.summary_file': 'it reads the sim summary from its log directory',
    'eha_sim.wait_for_subscribers': 'it counts its monitor and the recorder',
    'eha_controller.wait_for_subscribers': 'it counts its monitor and the recorder',
    'eha_sim.use_sim_time': 'use --mode',
    'eha_controller.use_sim_time': 'use --mode',
    'eha_reference.use_sim_time': 'use --mode',
}


def ros_arg(node: str, name: str, value: Any) -> list[str]:
    """``-p node:name:=value`` with the value written so rcl reads back its type."""
    if isinstance(value, bool):
        text = 'true' if value else 'false'
    elif isinstance(value, float):
        text = repr(value)
        if 'e' not in text and '.' not in text and 'n' not in text:
            text += '.0'
    else:
        text = str(value)
    return ['-p', f'{node}:{name}:={text}']


def process_specs(overrides: dict[str, dict[str, Any]], *, lockstep: bool, duration: float,
                  summary_file: Path, monitors: int = 1, record: Path | None = None,
                  params_file: Path | None = None, plant: str = 'sim',
                  device_port: int = 47800, one_process: bool = False,
                  realtime_priority: int = 0, expect_samples: int = 0) -> list[ProcessSpec]:
    """The node processes; ``overrides`` are the values given on the command line.

    ``plant='emulator'``: the plant side is the UDP driver node (named ``eha_sim``, so the
    file's ``eha_sim`` section and ``--set eha_sim.*`` reach it) talking to ``eha_emulator``
    on ``device_port`` (the emulator runs the plant model of the same section).

    ``expect_samples``: what the recorder waits for on stop (``joint_states`` samples; 0:
    unknown).

    ``one_process``: the three nodes run in one ``eha_composed`` process (one executor;
    ``eha_control.composed``); its command line carries every node's ``-p node:name:=``
    values, which rcl hands to the node of that name.  The plant must be the sim."""
    if one_process and plant != 'sim':
        msg = f'one_process needs the simulated plant, not {plant!r}'
        raise ValueError(msg)
    plant_spec = (ProcessSpec('eha_sim', 'eha_sim_node', 'eha_sim.sim_node') if plant == 'sim'
                  else ProcessSpec('eha_sim', 'eha_driver_node', 'eha_sim.driver_node',
                                   ['-r', '__node:=eha_sim']))
    specs = [
        plant_spec,
        ProcessSpec('eha_controller', 'eha_controller_node', 'eha_control.controller_node'),
        ProcessSpec('eha_reference', 'eha_reference_node', 'eha_control.reference_node'),
    ]
    watchers = monitors + sum(s.subscribes_ground_truth for s in specs)
    for s in specs:
        s.ros_args += ros_arg(s.name, 'use_sim_time', lockstep)
        if realtime_priority and s.name in ('eha_sim', 'eha_controller'):
            s.ros_args += ros_arg(s.name, 'realtime_priority', realtime_priority)
        for name, value in sorted(overrides.get(s.name, {}).items()):
            s.ros_args += ros_arg(s.name, name, value)
    # --- eha_recorder (issue 4, eha_control.recording): one more process; the sim waits
    # for its sim/ground_truth subscription, so the bag holds the run from sample 0.
    if record is not None:
        from eha_control import recording

        texts = [f"{n}.{k}={ros_arg(n, k, v)[1].split(':=', 1)[1]}"
                 for n in sorted(overrides) for k, v in sorted(overrides[n].items())]
        specs.append(ProcessSpec(recording.RECORDER_NODE, recording.RECORDER_EXECUTABLE,
                                 recording.RECORDER_MODULE,
                                 recording.recorder_args(record, params_file, texts,
                                                         expect_samples),
                                 subscribes_ground_truth=True))
        watchers += 1
    # --- end eha_recorder
    sim = specs[0]
    # the controller answers no sample before the same observers see its controller_state
    ctrl = next(s for s in specs if s.name == 'eha_controller')
    ctrl.ros_args += ros_arg('eha_controller', 'wait_for_subscribers', watchers)
    if one_process:  # the node specs become one process (their -p values are node-prefixed)
        from eha_control.composed import COMPOSED_NODES

        loop = [s for s in specs if s.name in COMPOSED_NODES]
        sim = ProcessSpec(COMPOSED_PROCESS, 'eha_composed', 'eha_control.composed',
                          [a for s in loop for a in s.ros_args])
        specs = [sim, *(s for s in specs if s.name not in COMPOSED_NODES)]
    sim.ros_args += ros_arg('eha_sim', 'duration', float(duration))
    sim.ros_args += ros_arg('eha_sim', 'summary_file', str(summary_file))
    sim.ros_args += ros_arg('eha_sim', 'wait_for_subscribers', watchers)
    if plant == 'emulator':  # --- the device emulator (issue 5): not a ROS node, first
        sim.ros_args += ros_arg('eha_sim', 'device_port', device_port)
        # the emulator is a Python process on a shared machine, not real-time firmware:
        # allow it stalls of up to 50 ms before its silence counts as a device fault
        sim.ros_args += ros_arg('eha_sim', 'sensor_timeout', 0.05)
        emu = ['--port', str(device_port)]
        for name, value in sorted(overrides.get('eha_sim', {}).items()):
            if name not in P.SCHEMA['eha_sim']:
                continue  # node-local (safety, scheduling): the driver node's, not the device's
            text = ros_arg('eha_sim', name, value)[1].split(':=', 1)[1]
            emu += ['--set', f'eha_sim.{name}={text}']
        specs.insert(0, ProcessSpec('eha_emulator', 'eha_emulator', 'eha_sim.emulator', emu,
                                    ros=False))
    return specs


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


def bound_udp_ports() -> set[int]:
    """UDP ports bound on this host (from /proc): the DDS ports of the domains in use."""
    ports: set[int] = set()
    for f in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            lines = Path(f).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 1 and ':' in parts[1]:
                ports.add(int(parts[1].rsplit(':', 1)[1], 16))
    return ports


def choose_domain_id() -> int:
    """A ROS_DOMAIN_ID whose DDS discovery/user ports nobody has bound here (1-100)."""
    bound = bound_udp_ports()
    start = os.getpid() % 100
    for i in range(100):
        d = 1 + (start + i) % 100
        base = 7400 + 250 * d
        if not any(p in bound for p in range(base, base + 250)):
            return d
    return 1 + start


class Monitor:
    """In-process listener: joins ``sim/ground_truth`` and ``controller_state`` by stamp."""

    def __init__(self, domain: int, rate_hz: float) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions

        from eha_msgs_py import contract as C

        self.C = C
        self.dt_ns = round(1e9 / rate_hz)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('eha_run_monitor', context=self.context)
        self.lock = threading.Lock()
        self.truth: dict[int, tuple[float, float]] = {}  #: stamp -> (x1, mL), unjoined
        self.ctrl: dict[int, tuple[float, float, float]] = {}  #: stamp -> (x1d, u, mL_hat)
        self.rows: list[tuple[int, float, float, float, float, float]] = []
        self.truth_count = 0  #: distinct samples (a re-published sample counts once)
        self.truth_last: int | None = None
        self.joined_last: int | None = None
        self.first_stamp: int | None = None
        self.sum_sq = 0.0
        self.n_sq = 0
        # controller_state first; sim/ground_truth only once that one has matched the
        # controller: the sim starts when it sees our ground-truth subscription, so by then
        # both are matched and no sample of either topic is missed (volatile durability).
        # raw subscriptions: the values are read straight from the CDR bytes (about half the
        # receive cost of building Python messages, and this process shares the 2 cores)
        gt = [n for n, _ in C.GROUND_TRUTH_SIGNALS]
        cs = [n for n, _ in C.CONTROLLER_SIGNALS]
        self._i_x1, self._i_mL = gt.index('x1'), gt.index('mL')
        self._i_x1d, self._i_u, self._i_mL_hat = cs.index('x1d'), cs.index('u'), cs.index('mL_hat')
        self._ctrl_sub = self.node.create_subscription(
            C.CONTROLLER_STATE.type, C.CONTROLLER_STATE.name, self._on_ctrl,
            C.CONTROLLER_STATE.qos(), raw=True)
        self._truth_sub: Any = None
        self._matched_at: float | None = None
        self.truth_first: int | None = None
        self._arm_timer = self.node.create_timer(0.02, self._arm)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.errors = 0
        self.first_error: str | None = None
        self.thread = threading.Thread(target=self._spin, name='eha-run-monitor', daemon=True)
        self.thread.start()

    def _arm(self) -> None:
        if self._truth_sub is not None:
            return
        if self._ctrl_sub.get_publisher_count() < 1:
            self._matched_at = None
            return
        # our side has matched; give the controller's side (its own discovery of us) time
        now = time.monotonic()
        if self._matched_at is None:
            self._matched_at = now
        if now - self._matched_at >= 0.5:
            C = self.C
            self._truth_sub = self.node.create_subscription(
                C.GROUND_TRUTH.type, C.GROUND_TRUTH.name, self._on_truth, C.GROUND_TRUTH.qos(),
                raw=True)
            self._arm_timer.cancel()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # noqa: BLE001 - keep monitoring; reported at the end
                self.errors += 1
                if self.first_error is None:
                    self.first_error = repr(exc)

    def _join(self, stamp: int, x1: float, mL: float, x1d: float, u: float, mL_hat: float
              ) -> None:
        if self.first_stamp is None:
            self.first_stamp = self.truth_first if self.truth_first is not None else stamp
        self.rows.append((stamp, x1, x1d, u, mL, mL_hat))
        if self.joined_last is None or stamp > self.joined_last:
            self.joined_last = stamp
        if (stamp - self.first_stamp) >= 0.1e9:
            e = x1 - x1d
            self.sum_sq += e * e
            self.n_sq += 1

    def _on_truth(self, data: bytes) -> None:
        stamp, p = self.C.read_signals_cdr(data)
        x1, mL = p[self._i_x1], p[self._i_mL]
        with self.lock:
            if self.truth_last is None or stamp > self.truth_last:
                self.truth_count += 1
                self.truth_last = stamp
                if self.truth_first is None:
                    self.truth_first = stamp
            c = self.ctrl.pop(stamp, None)
            if c is None:
                self.truth[stamp] = (x1, mL)
            else:
                self._join(stamp, x1, mL, *c)

    def _on_ctrl(self, data: bytes) -> None:
        stamp, p = self.C.read_signals_cdr(data)
        c = (p[self._i_x1d], p[self._i_u], p[self._i_mL_hat])
        with self.lock:
            t = self.truth.pop(stamp, None)
            if t is None:
                self.ctrl[stamp] = c
            else:
                self._join(stamp, t[0], t[1], *c)

    def progress(self) -> tuple[int, float | None]:
        with self.lock:
            rms = math.sqrt(self.sum_sq / self.n_sq) if self.n_sq else None
            return self.truth_count, rms

    def caught_up(self, n: int) -> bool:
        """``n`` samples seen and the newest one joined with its controller_state."""
        with self.lock:
            return self.truth_count >= n and self.joined_last == self.truth_last

    def arrays(self) -> dict[str, Any]:
        import numpy as np

        with self.lock:
            rows = sorted(set(self.rows))
        if not rows:
            return {}
        a = np.array(rows, dtype=float)
        s0 = self.truth_first if self.truth_first is not None else rows[0][0]  # sample 0
        k = np.array([round((r[0] - s0) / self.dt_ns) for r in rows])
        return {'k': k, 'x1': a[:, 1], 'x1d': a[:, 2], 'u': a[:, 3], 'mL': a[:, 4],
                'mL_hat': a[:, 5]}

    def close(self) -> None:
        import rclpy

        self._stop = True
        self.thread.join(5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='eha run', description='start the sim, controller and reference nodes, run, '
        'stop them, print metrics')
    ap.add_argument('--params', metavar='FILE', help='ROS 2 params file for every node '
                    '(default: the packaged config/eha.yaml)')
    ap.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                    help='realtime: wall clock at rate_hz; lockstep: the sim owns /clock and '
                    'waits for every command (deterministic, as fast as DDS allows)')
    ap.add_argument('--case', type=int, choices=(1, 2), help='load case (eha_sim.load_case)')
    ap.add_argument('--duration', type=float, default=5.0, metavar='S',
                    help='simulated seconds (default 5)')
    ap.add_argument('--seed', type=int, help='sensor noise seed (eha_sim.seed)')
    ap.add_argument('--delay', type=int, metavar='N', help='samples of command delay: sets '
                    'eha_sim.command_delay and eha_controller.delay_comp to N together (the '
                    "command for sample k acts from t_{k+N}: N periods to arrive); default: "
                    "the params file's")
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override a parameter (repeatable), e.g. eha_controller.K1=100.0')
    ap.add_argument('--json', action='store_true', help='print the metrics as JSON on stdout')
    ap.add_argument('--plant', choices=('sim', 'emulator'), default='sim',
                    help='the plant side: sim (eha_sim node) or emulator (the UDP driver node '
                    'eha_driver_node against eha_emulator on 127.0.0.1, realtime only)')
    ap.add_argument('--one-process', action='store_true',
                    help='run the sim, controller and reference nodes in one process with one '
                    'executor (eha_composed: intra-process delivery, less CPU per sample; '
                    'simulated plant only)')
    ap.add_argument('--realtime-priority', type=int, default=0, metavar='P',
                    help='realtime mode: SCHED_FIFO priority P (1-98) for the plant and '
                    'controller processes (their realtime_priority parameter; needs '
                    'CAP_SYS_NICE, else they warn and run normally); default 0: off')
    ap.add_argument('--timeout', type=float, metavar='S', help='give up after S wall seconds '
                    '(default: realtime duration + 60, lockstep 30 + 10 x duration)')
    ap.add_argument('--log-dir', metavar='DIR', help='keep node logs here (default: a '
                    'temporary directory, removed after a clean run)')
    ap.add_argument('--verbose', '-v', action='store_true',
                    help="show the nodes' log output on stderr as it comes")
    from eha_control import recording  # --- eha_recorder (issue 4): --bag DIR, --no-record

    recording.add_arguments(ap)
    return ap


def _cpu_now(procs: dict[str, subprocess.Popen]) -> dict[str, float | None]:
    """CPU seconds so far of each node process and of this one (the monitor)."""
    cpu = {n: _cpu_s(p.pid) for n, p in procs.items()}
    cpu['eha_run'] = _cpu_s(os.getpid())
    return cpu


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _stop(procs: dict[str, subprocess.Popen[bytes]]) -> None:
    """End every process (SIGINT, then SIGTERM, then SIGKILL).  The recorder goes first,
    while the nodes still run: a reliable reader that fell behind is repaired from the
    writers' history, which ends with the writer, so the recorder drains (its own SIGINT
    handling) before the publishers go."""
    from eha_control.recording import RECORDER_NODE

    first = {n: p for n, p in procs.items() if n == RECORDER_NODE}
    if first:
        _stop_all(first)
    _stop_all({n: p for n, p in procs.items() if n not in first})


def _stop_all(procs: dict[str, subprocess.Popen[bytes]]) -> None:
    for sig, wait in _STOP_SIGNALS:
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            return
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + wait
        while time.monotonic() < end and any(p.poll() is None for p in alive):
            time.sleep(0.05)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it if ``eha run`` dies without stopping it
    (SIGKILL, crash), so no node outlives its bring-up (Linux; elsewhere a no-op)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(encoding='utf-8', errors='replace').splitlines()
    except OSError:
        return ''
    return '\n'.join(text[-lines:])


def main(argv: list[str] | None = None) -> int:  # noqa: C901, PLR0912, PLR0915
    opts = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        params_file = Path(opts.params) if opts.params else P.config_path('eha.yaml')
        values = P.load_params(params_file)
        overrides: dict[str, dict[str, Any]] = {n: {} for n in P.NODES}
        sets = list(opts.set)
        if opts.case is not None:
            sets.insert(0, f'eha_sim.load_case={opts.case}')
        if opts.seed is not None:
            sets.insert(0, f'eha_sim.seed={opts.seed}')
        if opts.delay is not None:
            spec = P.SCHEMA['eha_sim']['command_delay']
            if not spec.lo <= opts.delay <= spec.hi:
                print(f'eha run: --delay must be an {spec.range_text()} (samples), '
                      f'got {opts.delay}', file=err)
                return 2
            sets[:0] = [f'eha_sim.command_delay={opts.delay}',
                        f'eha_controller.delay_comp={opts.delay}']
        for s in sets:
            key = s.split('=', 1)[0]
            if key in _RUN_OWNED:
                print(f'eha run: --set {s}: {key} is set by eha run itself '
                      f'({_RUN_OWNED[key]})', file=err)
                return 2
            P.parse_override(s, values, node_local=True)
            node, name = key.split('.', 1)
            overrides[node][name] = values[node][name]
    except P.ParamError as exc:
        print(f'eha run: {exc}', file=err)
        return 2
    if not (opts.duration > 0 and math.isfinite(opts.duration)):
        print(f'eha run: --duration must be > 0 s, got {opts.duration}', file=err)
        return 2
    rate = values['eha_sim']['rate_hz']
    if abs(rate - values['eha_controller']['rate_hz']) > 1e-9 * rate:
        print('eha run: eha_sim.rate_hz and eha_controller.rate_hz differ', file=err)
        return 2
    lockstep = opts.mode == 'lockstep'
    if values['eha_sim']['command_delay'] != values['eha_controller']['delay_comp']:
        print(f"eha run: warning: eha_sim.command_delay = {values['eha_sim']['command_delay']} "
              f"but eha_controller.delay_comp = {values['eha_controller']['delay_comp']}: the "
              'controller compensates a different delay than the plant applies', file=err)
    prio = REALTIME_PRIORITY
    if not prio.lo <= opts.realtime_priority <= prio.hi:
        print(f'eha run: --realtime-priority must be in [{prio.lo}, {prio.hi}], '
              f'got {opts.realtime_priority}', file=err)
        return 2
    if opts.one_process and opts.plant != 'sim':
        print(f'eha run: --one-process runs the simulated plant only (not --plant {opts.plant}):'
              ' a hardware driver keeps its own process', file=err)
        return 2
    if lockstep and opts.plant != 'sim':
        print(f'eha run: --plant {opts.plant} runs in real time only (--mode realtime)',
              file=err)
        return 2
    # --- eha_recorder (issue 4): where the bag goes (None with --no-record)
    from eha_control import recording

    try:
        bag = recording.bag_dir(opts)
    except ValueError as exc:
        print(f'eha run: {exc}', file=err)
        return 2
    # --- end eha_recorder
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if not os.environ.get('ROS_DOMAIN_ID'):
        os.environ['ROS_DOMAIN_ID'] = str(choose_domain_id())
    domain = int(os.environ['ROS_DOMAIN_ID'])
    keep_logs = opts.log_dir is not None
    log_dir = Path(opts.log_dir) if keep_logs else Path(tempfile.mkdtemp(prefix='eha_run_'))
    log_dir.mkdir(parents=True, exist_ok=True)
    summary_file = log_dir / 'sim_summary.json'
    summary_file.unlink(missing_ok=True)
    specs = process_specs(overrides, lockstep=lockstep, duration=opts.duration,
                          summary_file=summary_file, record=bag, params_file=params_file,
                          plant=opts.plant, device_port=_free_udp_port(),
                          one_process=opts.one_process,
                          realtime_priority=0 if lockstep else opts.realtime_priority,
                          # lockstep publishes every planned sample exactly once
                          expect_samples=int(round(opts.duration * rate)) + 1 if lockstep
                          else 0)
    timeout = opts.timeout or (opts.duration + 60.0 if not lockstep
                               else 30.0 + 10.0 * opts.duration)
    print(f'eha run: {opts.mode}, plant {opts.plant}'
          f'{" (one process)" if opts.one_process else ""}, {opts.duration:g} s, '
          f'params {params_file}, '
          f'ROS_DOMAIN_ID={domain}, logs {log_dir}', file=err)
    if bag is not None:  # --- eha_recorder (issue 4)
        print(f'eha run: recording to {bag}', file=err)

    def on_term(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt  # SIGTERM/SIGHUP: stop the nodes as for Ctrl-C

    old_handlers = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGHUP)}
    monitor = Monitor(domain, rate)
    import gc

    gc.collect()
    gc.freeze()  # the monitor thread shares this interpreter: no multi-ms full collections
    procs: dict[str, subprocess.Popen[bytes]] = {}
    died: dict[str, int | None] = {}  #: processes that ended before the run did
    logs: dict[str, Any] = {}
    cpu: dict[str, float | None] = {}  #: CPU time when the loop ended (the sim's summary)
    cpu0: dict[str, float | None] = {}  #: CPU time when the first sample arrived
    wall: float | None = None  #: first sample to the loop's end [s]
    t_first: float | None = None
    status = 'incomplete'
    t_start = time.monotonic()
    try:
        for s in specs:
            cmd = s.command(params_file)
            out: Any
            if opts.verbose:
                out = None
            else:
                out = logs[s.name] = (log_dir / f'{s.name}.log').open('wb')
            procs[s.name] = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT
                                             if out is not None else None,
                                             start_new_session=True,
                                             preexec_fn=_die_with_parent)
        n_expected = int(round(opts.duration * rate)) + 1
        last_print = t_start
        last_count = 0
        last_progress = t_start
        while True:
            time.sleep(0.1)
            now = time.monotonic()
            # a node that dies is reported once; the others (and the recorder) keep running
            # to the end of the run: the plant's watchdog takes over from a dead controller
            for n, p in procs.items():
                if n not in died and p.poll() is not None:
                    died[n] = p.returncode
                    print(f'eha run: {n} died (exit code {p.returncode}); the other nodes '
                          'keep running until the end of the run', file=err)
            if len(died) == len(procs):
                break
            if died.keys() & PLANT_PROCESSES and (
                    lockstep or t_first is None or now - t_first >= opts.duration + 0.5):
                break  # no plant, no samples: the run ends at its planned end
            if summary_file.exists():
                # the sim is done: the loop's CPU and wall time end here, before the waits
                # below (they once added 2.2 s of idle processes to a 5 s run's CPU window)
                cpu, wall = _cpu_now(procs), time.monotonic() - (t_first or t_start)
                # give the monitor a moment for the last messages.  In
                # realtime a sample whose tick came whole periods late was never published
                # (the summary's missed_samples): the sim's own count is what can arrive
                published = _published(summary_file, n_expected)
                end = now + 2.0
                while time.monotonic() < end and not monitor.caught_up(published):
                    time.sleep(0.05)
                if not monitor.caught_up(published):
                    with monitor.lock:
                        seen, joined = monitor.truth_count, len(monitor.rows)
                    print(f'eha run: the monitor has {joined} joined samples of {seen} seen '
                          f'({published} published): metrics cover those only', file=err)
                time.sleep(0.2)
                status = 'complete'
                break
            count, rms = monitor.progress()
            if count and t_first is None:
                t_first = now
                cpu0 = {n: _cpu_s(p.pid) for n, p in procs.items()}
                cpu0['eha_run'] = _cpu_s(os.getpid())
            if count > last_count:
                last_progress = now
            if now - last_print >= 1.0:
                rate_now = (count - last_count) / (now - last_print)
                rms_text = f'{rms * 1e3:.3f} mm' if rms is not None else '-'
                print(f'eha run: {now - t_start:6.1f} s wall, t = {count / rate:7.3f} s, '
                      f'RMS e1 {rms_text}, {rate_now:7.1f} samples/s', file=err)
                last_print, last_count = now, count
            if now - t_start > timeout:
                status = 'timeout'
                print(f'eha run: timed out after {timeout:g} s', file=err)
                break
            if not count and now - t_start > 45.0:
                status = 'no start'
                print('eha run: no sample within 45 s: the sim waits for the controller and for '
                      'every ground-truth subscriber (monitor, recorder); see the node logs in '
                      f'{log_dir}', file=err)
                break
            if count and now - last_progress > 15.0:
                status = 'stalled'
                print('eha run: no samples for 15 s: the loop stalled', file=err)
                break
        if died:
            status = 'node failed'
    except KeyboardInterrupt:
        status = 'interrupted'
        print('eha run: interrupted, stopping the nodes', file=err)
    finally:
        if wall is None:  # the run ended otherwise (a node died, timeout, interrupt)
            cpu, wall = _cpu_now(procs), time.monotonic() - (t_first or t_start)
        _stop(procs)
        for f in logs.values():
            f.close()
        monitor.close()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)

    codes = {n: p.returncode for n, p in procs.items()}
    failed = {n: c for n, c in codes.items() if c != 0}
    for n in failed:
        print(f'eha run: {n} exited with code {codes[n]}; its log ends with:\n'
              f'{_tail(log_dir / f"{n}.log")}', file=err)
    result = _metrics(monitor, values, opts.duration, rate, summary_file)
    # the run's identity, as `eha sim --json` prints it (rate_hz above is the measured one)
    sim_v, ctrl_v = values['eha_sim'], values['eha_controller']
    result.update({'params': str(params_file), 'case': sim_v['load_case'],
                   'delay': sim_v['command_delay'],
                   'noise': sim_v['noise'], 'observer': ctrl_v['observer'],
                   'seed': sim_v['seed'], 'wall_s': wall})
    result['mode'] = opts.mode
    result['one_process'] = opts.one_process
    result['realtime_priority'] = 0 if lockstep else opts.realtime_priority
    result['status'] = status
    # CPU of each node process while samples flowed (from /proc), % of one core
    result['cpu_percent'] = {
        n: (100.0 * (c - (cpu0.get(n) or 0.0)) / wall if c is not None and wall > 0 else None)
        for n, c in cpu.items()}
    result['exit_codes'] = codes
    result['died'] = sorted(died)  #: processes that ended before the run did
    if bag is not None:  # --- eha_recorder (issue 4): report of the bag, paths printed
        result.update(recording.finish(bag, params_file, err))
    if opts.json:
        print(json.dumps(result, indent=1))
    rms = result.get('rms_e1_m')
    print(f'eha run: {status}: {result.get("samples", 0)} samples, RMS e1 '
          f'{"-" if rms is None else f"{rms * 1e3:.4f} mm"}, rate '
          f'{result.get("rate_hz") or 0:.1f} samples/s, lost commands '
          f'{result.get("lost_commands")}, RTT p50/p99 '
          f'{_us(result.get("rtt_p50_s"))}/{_us(result.get("rtt_p99_s"))} us', file=err)
    if status == 'complete' and not failed and not keep_logs:
        shutil.rmtree(log_dir, ignore_errors=True)
    if failed or status in ('node failed', 'timeout', 'stalled', 'incomplete', 'no start'):
        return 1
    if status == 'interrupted':
        return 130
    return 0


def _us(v: Any) -> str:
    return '-' if v is None else f'{v * 1e6:.0f}'


def _published(summary_file: Path, planned: int) -> int:
    """Samples the sim published (its summary's ``samples``: planned less the missed)."""
    try:
        n = json.loads(summary_file.read_text(encoding='utf-8')).get('samples')
    except (OSError, ValueError):
        return planned
    return n if isinstance(n, int) and 0 <= n <= planned else planned


def _metrics(monitor: Monitor, values: dict[str, dict[str, Any]], duration: float,
             rate: float, summary_file: Path) -> dict[str, Any]:
    import numpy as np

    from eha_control.metrics import compute_metrics

    a = monitor.arrays()
    out: dict[str, Any] = {}
    if a:
        t = a['k'] * (1.0 / rate)
        diverged = not bool(np.all(np.isfinite(a['x1'])) and np.all(np.abs(a['x1']) < 1.0))
        out = compute_metrics(
            t=t, x1=a['x1'], x1d=a['x1d'], u=a['u'], mL=a['mL'], mL_hat=a['mL_hat'],
            i_max=min(values['eha_controller']['i_max'], values['eha_sim']['i_max']),
            position_limit=values['eha_sim']['position_range'] / 2.0,
            diverged=diverged, duration=duration)
    else:
        out = {'samples': 0, 'stable': False}
    try:
        summary = json.loads(summary_file.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        summary = {}
    # samples the sim published that the metrics do not cover (start, gaps and end)
    published = summary.get('samples')
    n_pub = published if isinstance(published, int) else (int(a['k'][-1]) + 1 if a else 0)
    out['monitor_missing'] = max(0, n_pub - (len(a['k']) if a else 0))
    out['monitor_errors'] = monitor.errors
    if monitor.first_error:
        out['monitor_first_error'] = monitor.first_error
    for key in ('rate_hz', 'lost_commands', 'rtt_p50_s', 'rtt_p99_s', 'rtt_max_s',
                'missed_samples', 'late_commands'):
        out[key] = summary.get(key)
    out['sim_samples'] = summary.get('samples')
    out['sim_realtime_priority_applied'] = summary.get('realtime_priority_applied')
    return out


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
