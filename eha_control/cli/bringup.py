"""``eha run``'s orchestration: which processes, with which ROS arguments, and their lifetime.

Every node runs as its own process, the way ``ros2 run`` would start it (the console script
if it is on PATH, else ``python -m <module>``), with
``--ros-args --params-file FILE -p <node>:<param>:=<value> ...`` (node-qualified, so a
``--set`` beats the file's section).  The processes are a list of ``ProcessSpec``
(``process_specs``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eha_control import params as P

__all__ = ['COMPOSED_PROCESS', 'EMULATOR_PRIORITY', 'PLANT_PROCESSES', 'RUN_OWNED',
           'ProcessSpec', 'bound_udp_ports', 'choose_domain_id', 'cpu_now', 'cpu_seconds',
           'die_with_parent', 'domain_in_use', 'free_udp_port', 'log_tail', 'process_specs',
           'ros_arg', 'stop_processes']


#: ``--plant emulator``: the device emulator's SCHED_FIFO priority (0: normal scheduling).
#: Measured 2026-12-17 on this VM beside other engineers' work (load 2-3), 5 s at 5 samples
#: per message: normal scheduling 35-63 watchdog trips, the emulator woken up to 20 ms
#: late; FIFO 14-16 trips, at most 4 ms late.  Refused inside robot-class's cgroup.
EMULATOR_PRIORITY = 20

#: the plant side: when it dies the run cannot go on (its end is still waited for)
PLANT_PROCESSES = frozenset({'eha_sim', 'eha_emulator', 'eha_composed'})


#: ``--one-process``: the process that holds the sim, controller and reference nodes
COMPOSED_PROCESS = 'eha_composed'


_STOP_SIGNALS = ((signal.SIGINT, 10.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0))


#: the reference's niceness: its previews reach 32 samples ahead, it can wait a few ms
REFERENCE_NICE = 5
#: the recorder's: the writers' history holds 5 s of what it has not taken yet
RECORDER_NICE = 10


def start_nice(nice: int) -> None:
    """In a new node process before its first thread: add ``nice`` to its niceness (an
    unprivileged process may always raise it)."""
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass


@dataclass
class ProcessSpec:
    """One process of the bring-up."""

    name: str  #: ROS node name (and params-file section)
    executable: str  #: console script (``ros2 run eha_joint <executable>``)
    module: str  #: ``python -m`` fallback
    ros_args: list[str] = field(default_factory=list)  #: after ``--params-file FILE``
    subscribes_ground_truth: bool = False  #: the sim waits for it before sample 0
    ros: bool = True  #: False: not a ROS node (the emulator): ``--params FILE`` + ros_args
    #: niceness the process starts with (every thread it creates inherits it): the observers
    #: (reference, recorder) yield the CPU to the loop's plant and controller when they
    #: contend for it (docs/performance.md, "Scheduling")
    nice: int = 0

    def head(self) -> list[str]:
        """The executable: the console script installed with this interpreter (else the one
        on PATH), else ``python -m``: the way ``ros2 run`` would start it."""
        here = Path(sys.executable).parent / self.executable
        exe = str(here) if here.is_file() and os.access(here, os.X_OK) else shutil.which(
            self.executable)
        return [exe] if exe else [sys.executable, '-m', self.module]

    def arguments(self, params_file: Path) -> list[str]:
        """The command line after the executable (what its ``sys.argv[1:]`` holds)."""
        if not self.ros:
            return ['--params', str(params_file), *self.ros_args]
        return ['--ros-args', '--params-file', str(params_file), *self.ros_args]

    def command(self, params_file: Path) -> list[str]:
        """The whole command line: ``head() + arguments()``."""
        return [*self.head(), *self.arguments(params_file)]

    def argv0(self) -> str:
        """``sys.argv[0]`` of the started process: the console script, or with
        ``python -m`` the module's file."""
        head = self.head()
        if len(head) == 1:
            return head[0]
        import importlib.util

        spec = importlib.util.find_spec(self.module)
        return str(spec.origin) if spec is not None and spec.origin else self.module


#: node-local parameters that ``eha run`` sets on its own: ``--set`` refuses them
RUN_OWNED = {
    'eha_sim.duration': 'use --duration',
    'eha_sim.summary_file': 'it reads the sim summary from its log directory',
    'eha_sim.wait_for_subscribers': 'it counts its monitor and the recorder',
    'eha_controller.wait_for_subscribers': 'it counts its monitor and the recorder',
    'eha_sim.wait_for_readers': 'it counts the recorder (start-up handshake)',
    'eha_controller.wait_for_readers': 'it counts the recorder (start-up handshake)',
    'eha_reference.wait_for_readers': 'it counts the recorder (start-up handshake)',
    'eha_sim.use_sim_time': 'use --mode',
    'eha_sim.autostart': "it drives the plant's lifecycle (configure, activate) itself",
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


def _recorder_spec(overrides: dict[str, dict[str, Any]], record: Path,
                   params_file: Path | None, expect_samples: int,
                   realtime_priority: int) -> ProcessSpec:
    """``eha_recorder`` (``eha_control.cli.recording``) for a bag at ``record``."""
    from eha_control.cli import recording

    texts = [f"{n}.{k}={ros_arg(n, k, v)[1].split(':=', 1)[1]}"
             for n in sorted(overrides) for k, v in sorted(overrides[n].items())]
    return ProcessSpec(recording.RECORDER_NODE, recording.RECORDER_EXECUTABLE,
                       recording.RECORDER_MODULE,
                       [*recording.recorder_args(record, params_file, texts, expect_samples,
                                                 realtime_priority),
                        *ros_arg(recording.RECORDER_NODE, 'defer_ground_truth', False)],
                       subscribes_ground_truth=True, nice=RECORDER_NICE)


def _emulator_spec(sim: ProcessSpec, overrides: dict[str, dict[str, Any]],
                   device_port: int) -> ProcessSpec:
    """``eha_emulator`` for ``plant='emulator'``: the device on ``device_port``, with the
    plant section's model and device-safety values; the driver node (``sim``) told to reach
    it there."""
    sim.ros_args += ros_arg('eha_sim', 'device_port', device_port)
    # the emulator is a Python process on a shared machine, not real-time firmware:
    # allow it stalls of up to 50 ms before its silence counts as a device fault
    sim.ros_args += ros_arg('eha_sim', 'sensor_timeout', 0.05)
    # the emulator stands for firmware on a device of its own, which this host's load
    # does not stall: SCHED_FIFO where permitted (its log says; it takes ~10 % of a
    # core and sleeps between messages, so it starves nobody)
    emu = ['--port', str(device_port), '--realtime-priority', str(EMULATOR_PRIORITY)]
    from eha_control.params.node_local import DEVICE_SAFETY

    for name, value in sorted(overrides.get('eha_sim', {}).items()):
        if name not in P.SCHEMA['eha_sim'] and name not in DEVICE_SAFETY:
            continue  # node-local (run length, scheduling): the driver node's only
        text = ros_arg('eha_sim', name, value)[1].split(':=', 1)[1]
        emu += ['--set', f'eha_sim.{name}={text}']
    return ProcessSpec('eha_emulator', 'eha_emulator', 'eha_sim.device.emulator', emu,
                       ros=False)


def process_specs(overrides: dict[str, dict[str, Any]], *, lockstep: bool, duration: float,
                  summary_file: Path, monitors: int = 1, record: Path | None = None,
                  params_file: Path | None = None, plant: str = 'sim',
                  device_port: int = 47800, one_process: bool = False,
                  realtime_priority: int = 0, expect_samples: int = 0,
                  managed: bool = False) -> list[ProcessSpec]:
    """The node processes; ``overrides`` are the values given on the command line.

    ``plant='emulator'``: the plant side is the UDP driver node (named ``eha_sim``, so the
    file's ``eha_sim`` section and ``--set eha_sim.*`` reach it) talking to ``eha_emulator``
    on ``device_port`` (the emulator runs the plant model of the same section).

    ``expect_samples``: what the recorder waits for on stop (samples of each series topic;
    0: unknown).  With ``realtime_priority`` the recorder runs under SCHED_FIFO below it.

    ``one_process``: the three nodes run in one ``eha_composed`` process (one executor;
    ``eha_sim.ros.composed``); its command line carries every node's ``-p node:name:=``
    values, which rcl hands to the node of that name.  The plant must be the sim.

    ``managed``: the plant starts with ``autostart: false`` and waits in 'unconfigured' for
    a lifecycle manager (``eha run``'s, ``eha_control.ros.monitor.PlantLifecycle``)."""
    if one_process and plant != 'sim':
        msg = f'one_process needs the simulated plant, not {plant!r}'
        raise ValueError(msg)
    plant_spec = (ProcessSpec('eha_sim', 'eha_sim_node', 'eha_sim.ros.sim_node') if plant == 'sim'
                  else ProcessSpec('eha_sim', 'eha_driver_node', 'eha_sim.ros.driver_node',
                                   ['-r', '__node:=eha_sim']))
    specs = [
        plant_spec,
        ProcessSpec('eha_controller', 'eha_controller_node', 'eha_control.ros.controller_node'),
        ProcessSpec('eha_reference', 'eha_reference_node', 'eha_control.ros.reference_node',
                    nice=REFERENCE_NICE),
    ]
    watchers = monitors + sum(s.subscribes_ground_truth for s in specs)
    for s in specs:
        s.ros_args += ros_arg(s.name, 'use_sim_time', lockstep)
        # the start-up handshake: each writer of the loop waits for its readers, the
        # recorder's included (eha_control.params.node_local.WAIT_FOR_READERS)
        s.ros_args += ros_arg(s.name, 'wait_for_readers', int(record is not None))
        if realtime_priority and s.name in ('eha_sim', 'eha_controller'):
            s.ros_args += ros_arg(s.name, 'realtime_priority', realtime_priority)
        for name, value in sorted(overrides.get(s.name, {}).items()):
            s.ros_args += ros_arg(s.name, name, value)
    # the recorder: one more process; the sim waits for its sim/ground_truth subscription,
    # so the bag holds the run from sample 0
    if record is not None:
        specs.append(_recorder_spec(overrides, record, params_file, expect_samples,
                                    realtime_priority))
        watchers += 1
    sim = specs[0]
    # the controller answers no sample before the same observers see its controller_state
    ctrl = next(s for s in specs if s.name == 'eha_controller')
    ctrl.ros_args += ros_arg('eha_controller', 'wait_for_subscribers', watchers)
    if one_process:  # the node specs become one process (their -p values are node-prefixed)
        from eha_sim.ros.composed import COMPOSED_NODES

        loop = [s for s in specs if s.name in COMPOSED_NODES]
        sim = ProcessSpec(COMPOSED_PROCESS, 'eha_composed', 'eha_sim.ros.composed',
                          [a for s in loop for a in s.ros_args])
        specs = [sim, *(s for s in specs if s.name not in COMPOSED_NODES)]
    sim.ros_args += ros_arg('eha_sim', 'duration', float(duration))
    sim.ros_args += ros_arg('eha_sim', 'summary_file', str(summary_file))
    sim.ros_args += ros_arg('eha_sim', 'wait_for_subscribers', watchers)
    if managed:
        sim.ros_args += ros_arg('eha_sim', 'autostart', False)
    if plant == 'emulator':  # the device emulator: not a ROS node, first
        specs.insert(0, _emulator_spec(sim, overrides, device_port))
    return specs


def free_udp_port() -> int:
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


#: the RTPS port mapping (DDSI-RTPS 9.6.1.1): domain d's ports are PB + DG d ... + DG - 1
_PORT_BASE, _DOMAIN_GAIN = 7400, 250


def domain_in_use(domain: int, bound: set[int]) -> bool:
    """Any of ``domain``'s DDS discovery/user ports among ``bound`` (``bound_udp_ports``)."""
    base = _PORT_BASE + _DOMAIN_GAIN * domain
    return any(p in bound for p in range(base, base + _DOMAIN_GAIN))


def choose_domain_id() -> int:
    """A ROS_DOMAIN_ID whose DDS discovery/user ports nobody has bound here (1-100)."""
    bound = bound_udp_ports()
    start = os.getpid() % 100
    for i in range(100):
        d = 1 + (start + i) % 100
        if not domain_in_use(d, bound):
            return d
    return 1 + start


def cpu_now(procs: dict[str, subprocess.Popen]) -> dict[str, float | None]:
    """CPU seconds so far of each node process and of this one (the monitor)."""
    cpu = {n: cpu_seconds(p.pid) for n, p in procs.items()}
    cpu['eha_run'] = cpu_seconds(os.getpid())
    return cpu


def cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def stop_processes(procs: dict[str, subprocess.Popen[bytes]], *, finished: bool = True,
                   readers_done: bool = False) -> None:
    """End every process (SIGINT, then SIGTERM, then SIGKILL).  The recorder goes first,
    while the nodes still run: a reliable reader that fell behind is repaired from the
    writers' history, which ends with the writer, so the recorder drains (its own SIGINT
    handling: until it holds every expected sample) before the publishers go.

    ``finished``: the plant completed its run; it ends by itself once every reader
    acknowledged its last samples, and is given up to 5 s for that first (its own wait is
    3.5 s), unless ``readers_done``: ``eha run``'s own readers hold the whole run already
    (the monitor has closed), so the only reader that may still need the writers is the
    recorder, whose drain comes first anyway.  A reader acknowledges on the writer's
    heartbeat (every 3 s in Fast DDS), so waiting for the plant would mostly wait for that."""
    from eha_control.cli.recording import RECORDER_NODE

    # a plant that finished its run ends by itself once every reader acknowledged its last
    # samples (it waits for that): let it, so no reader loses the run's tail
    plant = ([p for n, p in procs.items() if n in PLANT_PROCESSES]
             if finished and not readers_done else [])
    end = time.monotonic() + 5.0
    while time.monotonic() < end and any(p.poll() is None for p in plant):
        time.sleep(0.05)
    first = {n: p for n, p in procs.items() if n == RECORDER_NODE}
    if first:
        _stop_all(first)
    _stop_all({n: p for n, p in procs.items() if n not in first})


def _stop_all(procs: dict[str, subprocess.Popen[bytes]]) -> None:
    for sig, wait in _STOP_SIGNALS:
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            return
        if sig == signal.SIGTERM:  # SIGINT was not enough: first, where each is stuck
            _dump_stacks(alive)
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + wait
        while time.monotonic() < end and any(p.poll() is None for p in alive):
            time.sleep(0.05)


def _dump_stacks(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGUSR1: each of our processes (``run_nodes``, the emulator) writes its threads'
    Python stacks to its log (faulthandler) and runs on."""
    for p in procs:
        try:
            p.send_signal(signal.SIGUSR1)
        except ProcessLookupError:
            pass
    time.sleep(0.3)


def die_with_parent() -> None:
    """In the child, before exec: SIGTERM it if ``eha run`` dies without stopping it
    (SIGKILL, crash), so no node outlives its bring-up (Linux; elsewhere a no-op)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def log_tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(encoding='utf-8', errors='replace').splitlines()
    except OSError:
        return ''
    return '\n'.join(text[-lines:])
