"""``eha run`` — one-command bring-up of the sim, controller and reference nodes.

In four steps: **resolve** the parameters (the params file, ``--set``/``--case``/``--seed``/
``--delay``), **launch** every node as its own process the way ``ros2 run`` would
(``eha_control.cli.bringup``), **supervise** the run (progress on stderr from the plant's
``/diagnostics``, node deaths, the end of the run: the sim's summary file), and
**summarise** (stop the nodes, the recorder first; the metrics from the bag's report, or
with ``--no-record`` from the monitor's samples; ``--json``: the keys of ``eha sim --json``
plus the live loop's: samples planned/published/fresh/buffered/uncovered, RTT percentiles,
``first_sample_s``, CPU per process and in total).

The plant is a lifecycle node started with ``autostart: false``: ``eha run`` configures and
activates it itself through its ``change_state`` service, from the monitor's thread
(``eha_control.ros.monitor.PlantLifecycle``; the progress lines show each transition), and
deactivates it (0 A) before stopping a run that did not finish.

``--only plant|control`` starts one side, for two hosts (``docs/two_hosts.md``): the plant
(the sim, or ``--plant emulator``'s driver and emulator) or the control side (controller,
reference, recorder unless ``--no-record``).  Each side prints the same progress and summary as
far as it can know them: the plant side its own summary file (no tracking error: the
reference is on the other host); the control side the plant's figures from its last
``/diagnostics`` (which carry the plant's summary), the controller's ``/diagnostics`` and
the bag's report (or, with ``--no-record``, the monitor's metrics).  The control side's run
ends when the plant's ``/diagnostics`` say it is done.

Exit codes: 0 run complete and every node exited cleanly; 1 a node failed, or the run did
not complete; 2 bad usage or bad parameters; 130 interrupted.
"""

from __future__ import annotations

import argparse
import faulthandler
import gc
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eha_control import params
from eha_control.analysis.loop import LoopTiming
from eha_control.cli.bringup import (PLANT_PROCESSES, RUN_OWNED, choose_domain_id, cpu_now,
                                     free_udp_port, log_tail, process_specs, stop_processes)
from eha_control.cli.launcher import EXEC_ENV, ForkedProcess, Launcher
from eha_control.params.node_local import REALTIME_PRIORITY
from eha_control.ros.monitor import Monitor

__all__ = ['Monitor', 'RunPlan', 'build_parser', 'main']


def build_parser() -> argparse.ArgumentParser:
    """``eha run``'s options."""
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
    ap.add_argument('--delay', type=int, metavar='N', help='samples of command deadline: '
                    'sets eha_sim.command_delay and eha_controller.delay_comp to N together '
                    "(the horizon answering a message starts N samples after its newest); "
                    "default: the params file's")
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override a parameter (repeatable), e.g. eha_controller.K1=100.0')
    ap.add_argument('--json', action='store_true', help='print the metrics as JSON on stdout')
    ap.add_argument('--plant', choices=('sim', 'emulator'), default='sim',
                    help='the plant side: sim (eha_sim node) or emulator (the UDP driver node '
                    'eha_driver_node against eha_emulator on 127.0.0.1, realtime only)')
    ap.add_argument('--one-process', action='store_true',
                    help='run the sim, controller and reference nodes in one process with one '
                    'executor (eha_composed; simulated plant only)')
    ap.add_argument('--realtime-priority', type=int, default=0, metavar='P',
                    help='realtime mode: SCHED_FIFO priority P (1-98) for the plant and '
                    'controller processes (needs CAP_SYS_NICE, else they warn and run '
                    'normally); default 0: off.  Use it only where the loop fits with margin: '
                    'FIFO processes that do not fit starve everything else')
    ap.add_argument('--timeout', type=float, metavar='S', help='give up after S wall seconds '
                    '(default: realtime duration + 60, lockstep 30 + 10 x duration)')
    ap.add_argument('--log-dir', metavar='DIR', help='keep node logs here (default: a '
                    'temporary directory, removed after a clean run)')
    ap.add_argument('--verbose', '-v', action='store_true',
                    help="show the nodes' log output on stderr as it comes")
    ap.add_argument('--exec', action='store_true',
                    help='start every node with exec, as ros2 run would (default: fork them '
                    'from this warm interpreter, which has imported rclpy and the node '
                    f'modules once; {EXEC_ENV}=1 does the same as this option)')
    add_side_arguments(ap)
    from eha_control.cli import recording

    recording.add_arguments(ap)
    return ap


class UsageError(ValueError):
    """Bad options or parameters: one line, exit 2."""


@dataclass
class RunPlan:
    """What ``resolve`` decided: the run's parameters, processes and files."""

    opts: argparse.Namespace
    params_file: Path
    values: dict[str, dict[str, Any]]
    overrides: dict[str, dict[str, Any]]
    timing: LoopTiming
    bag: Path | None
    lockstep: bool
    rate: float
    log_dir: Path = field(default_factory=Path)
    summary_file: Path = field(default_factory=Path)
    domain: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def planned(self) -> int:
        """Samples the run publishes: round(duration rate) + 1."""
        return int(round(self.opts.duration * self.rate)) + 1


# ------------------------------------------------------------------------------ resolve
def resolve(opts: argparse.Namespace) -> RunPlan:
    """The run's parameters and files, or ``UsageError`` naming what is wrong."""
    try:
        params_file = Path(opts.params) if opts.params else params.config_path('eha.yaml')
        values = params.load_params(params_file)
        overrides: dict[str, dict[str, Any]] = {n: {} for n in params.NODES}
        for s in _sets(opts):
            key = s.split('=', 1)[0]
            if key in RUN_OWNED:
                msg = f'--set {s}: {key} is set by eha run itself ({RUN_OWNED[key]})'
                raise UsageError(msg)
            params.parse_override(s, values, node_local=True)
            node, name = key.split('.', 1)
            overrides[node][name] = values[node][name]
        timing = LoopTiming.from_params(values)
    except (params.ParamError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if not (opts.duration > 0 and math.isfinite(opts.duration)):
        msg = f'--duration must be > 0 s, got {opts.duration}'
        raise UsageError(msg)
    rate = values['eha_sim']['rate_hz']
    if abs(rate - values['eha_controller']['rate_hz']) > 1e-9 * rate:
        msg = 'eha_sim.rate_hz and eha_controller.rate_hz differ'
        raise UsageError(msg)
    lockstep = opts.mode == 'lockstep'
    prio = REALTIME_PRIORITY
    if not prio.lo <= opts.realtime_priority <= prio.hi:
        msg = f'--realtime-priority must be in [{prio.lo}, {prio.hi}], got {opts.realtime_priority}'
        raise UsageError(msg)
    if opts.one_process and opts.plant != 'sim':
        msg = (f'--one-process runs the simulated plant only (not --plant {opts.plant}): a '
               'hardware driver keeps its own process')
        raise UsageError(msg)
    if lockstep and opts.plant != 'sim':
        msg = f'--plant {opts.plant} runs in real time only (--mode realtime)'
        raise UsageError(msg)
    from eha_control.cli import recording

    try:
        bag = recording.bag_dir(opts)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if getattr(opts, 'only', None) == 'plant':
        bag = None  # the recorder runs on the control side
    _check_side(opts)
    plan = RunPlan(opts, params_file, values, overrides, timing, bag, lockstep, rate)
    sim, ctl = values['eha_sim'], values['eha_controller']
    if sim['command_delay'] != ctl['delay_comp']:
        plan.warnings.append(
            f"eha_sim.command_delay = {sim['command_delay']} but eha_controller.delay_comp = "
            f"{ctl['delay_comp']}: the controller compensates a different delay than the "
            'plant gives it')
    return plan


def _sets(opts: argparse.Namespace) -> list[str]:
    sets = list(opts.set)
    if opts.case is not None:
        sets.insert(0, f'eha_sim.load_case={opts.case}')
    if opts.seed is not None:
        sets.insert(0, f'eha_sim.seed={opts.seed}')
    if opts.delay is not None:
        spec = params.SCHEMA['eha_sim']['command_delay']
        if not spec.lo <= opts.delay <= spec.hi:
            msg = f'--delay must be an {spec.range_text()} (samples), got {opts.delay}'
            raise UsageError(msg)
        sets[:0] = [f'eha_sim.command_delay={opts.delay}',
                    f'eha_controller.delay_comp={opts.delay}']
    return sets


# ------------------------------------------------------------------------------- launch
Proc = subprocess.Popen[bytes] | ForkedProcess  #: a node process (launcher.ForkedProcess)


def launch(plan: RunPlan, launcher: Launcher) -> tuple[dict[str, Proc], dict[str, Any]]:
    """Start the processes (the emulator first, the plant, the controller, the reference,
    the recorder); their log files.  Before this process has a DDS participant or a thread
    of its own: the launcher forks them from here (``eha_control.cli.launcher``)."""
    opts = plan.opts
    only = getattr(opts, 'only', None)
    specs = process_specs(plan.overrides, lockstep=plan.lockstep, duration=opts.duration,
                          summary_file=plan.summary_file,
                          monitors=(opts.readers if only == 'plant'
                                    else Monitor.subscriptions(series=plan.bag is None)),
                          record=plan.bag, params_file=plan.params_file, plant=opts.plant,
                          device_port=free_udp_port(), one_process=opts.one_process,
                          realtime_priority=0 if plan.lockstep else opts.realtime_priority,
                          expect_samples=plan.planned, managed=only != 'control')
    specs = side_specs(specs, only)
    launcher.warm_up(s.module for s in specs)
    gc.collect()
    gc.freeze()  # (the children inherit it: their own collections skip the warm imports)
    procs: dict[str, Proc] = {}
    logs: dict[str, Any] = {}
    for s in specs:
        out: Any = None
        if not opts.verbose:
            out = logs[s.name] = (plan.log_dir / f'{s.name}.log').open('wb')
        procs[s.name] = launcher.start(s, out)
    if launcher.fallback:
        print(f'eha run: the nodes start by exec ({launcher.fallback})', file=sys.stderr)
    return procs, logs


# ---------------------------------------------------------------------------- supervise
@dataclass
class Supervision:
    """How the run went, as ``supervise`` saw it."""

    status: str = 'incomplete'
    died: dict[str, int | None] = field(default_factory=dict)
    cpu_end: dict[str, float | None] = field(default_factory=dict)
    cpu_first: dict[str, float | None] = field(default_factory=dict)
    t_first: float | None = None  #: monotonic time the first sample was seen published
    #: (monotonic time, CPU seconds of each process), every 0.1 s until the first sample is
    #: seen: the plant's ``/diagnostics`` says so up to a second late, so the CPU window
    #: starts at the snapshot before the plant's own first-publish time
    cpu_trace: list[tuple[float, dict[str, float | None]]] = field(default_factory=list)
    caught_up: bool = False  #: the monitor holds every published sample (complete runs)
    t_end: float | None = None  #: monotonic time the sim's summary appeared


def supervise(plan: RunPlan, procs: dict[str, Proc], monitor: Monitor,
              t_start: float) -> Supervision:
    """Watch the run until the sim's summary appears, a plant process dies, or it stalls."""
    opts, err, sup = plan.opts, sys.stderr, Supervision()
    timeout = opts.timeout or (opts.duration + 60.0 if not plan.lockstep
                               else 30.0 + 10.0 * opts.duration)
    last_print, last_count, last_progress = t_start, 0, t_start
    try:
        while True:
            time.sleep(0.1)
            now = time.monotonic()
            if _run_over(plan, monitor):
                sup.cpu_end, sup.t_end = cpu_now(procs), now  # the loop's end: CPU stops here
                sup.caught_up = _wait_for_monitor(plan, monitor)
                sup.status = 'complete'
                break
            for n, p in procs.items():
                if n not in sup.died and p.poll() is not None:
                    sup.died[n] = p.returncode
                    print(f'eha run: {n} died (exit code {p.returncode}); the other nodes '
                          'keep running until the end of the run', file=err)
            if sup.died.keys() & PLANT_PROCESSES or len(sup.died) == len(procs):
                break  # no plant, no samples
            if monitor.lifecycle is not None:
                for text in monitor.lifecycle.take_events():
                    print(f'eha run: lifecycle: {text}', file=err)
            count = monitor.samples_published()
            if sup.t_first is None:
                sup.cpu_trace.append((now, cpu_now(procs)))
                if count:
                    sup.t_first, sup.cpu_first = sup.cpu_trace[-1]
            if count > last_count:
                last_progress = now
            if now - last_print >= 1.0:
                d = monitor.diag()
                rms = monitor.rms_so_far()
                print(f'eha run: {now - t_start:6.1f} s wall, t = {count / plan.rate:7.3f} s, '
                      f'{(count - last_count) / (now - last_print):7.1f} samples/s, uncovered '
                      f'{d.get("samples_uncovered", "-")}, buffered '
                      f'{d.get("samples_buffered", "-")}'
                      + (f', RMS e1 {rms * 1e3:.3f} mm' if rms is not None else ''), file=err)
                last_print, last_count = now, count
            if now - t_start > timeout:
                sup.status = 'timeout'
                print(f'eha run: timed out after {timeout:g} s', file=err)
                break
            if not count and now - t_start > 45.0:
                sup.status = 'no start'
                print('eha run: no sample within 45 s: the sim waits for the controller and for '
                      'every ground-truth subscriber (monitor, recorder); see the node logs in '
                      f'{plan.log_dir}', file=err)
                break
            if count and now - last_progress > 15.0:
                sup.status = 'stalled'
                print('eha run: no samples for 15 s: the loop stalled', file=err)
                break
        if sup.died and sup.status != 'complete':
            sup.status = 'node failed'
    except KeyboardInterrupt:
        sup.status = 'interrupted'
        print('eha run: interrupted, stopping the nodes', file=err)
    if sup.t_end is None:
        sup.cpu_end, sup.t_end = cpu_now(procs), time.monotonic()
    return sup


def _wait_for_monitor(plan: RunPlan, monitor: Monitor) -> bool:
    published = _plant_summary(plan, monitor).get('samples_published', plan.planned)
    end = time.monotonic() + 2.0
    while time.monotonic() < end and not monitor.caught_up(published):
        time.sleep(0.05)
    if not monitor.caught_up(published):
        print(f'eha run: the monitor joined {len(monitor.rows)} of {published} published '
              'samples: metrics cover those only', file=sys.stderr)
        return False
    return True


def _summary(path: Path) -> dict[str, Any]:
    try:
        out = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {}
    return out if isinstance(out, dict) else {}


# ---------------------------------------------------------------------------- summarise
def summarise(plan: RunPlan, procs: dict[str, Proc], monitor: Monitor | None,
              sup: Supervision, t_start: float, launcher: Launcher | None = None
              ) -> dict[str, Any]:
    """The metrics and the run's figures (after the nodes stopped)."""
    summary = _plant_summary(plan, monitor)
    values, opts = plan.values, plan.opts
    only = getattr(opts, 'only', None)
    result: dict[str, Any] = {}
    if only == 'plant':
        result.update(_plant_side_metrics())
    elif plan.bag is None:
        result.update(_monitor_metrics(monitor, values, opts.duration, plan.rate) if monitor
                      else {'samples': 0, 'stable': False})
    else:
        from eha_control.cli import recording

        result.update(recording.finish(plan.bag, plan.params_file, sys.stderr))
        result.update(_report_metrics(result.get('report_json')))
    sim_v, ctrl_v = values['eha_sim'], values['eha_controller']
    result.update({
        'params': str(plan.params_file), 'case': sim_v['load_case'],
        'delay': sim_v['command_delay'], 'samples_per_message': plan.timing.batch,
        'horizon': plan.timing.horizon, 'noise': sim_v['noise'],
        'observer': ctrl_v['observer'], 'seed': sim_v['seed'], 'mode': opts.mode,
        'one_process': opts.one_process, 'status': sup.status,
        'realtime_priority': 0 if plan.lockstep else opts.realtime_priority,
        'realtime_priority_applied': summary.get('realtime_priority_applied'),
        'samples_planned': plan.planned,
    })
    for key in ('samples_published', 'samples_fresh', 'samples_buffered', 'samples_uncovered',
                'samples_idle', 'samples_safe', 'watchdog_trips', 'rate_hz', 'late_commands',
                'commands_received', 'rtt_p50_s', 'rtt_p99_s', 'rtt_max_s', 'late_wakeups',
                'max_wakeup_lateness_s', 'stroke_contacts', 'rejected_total'):
        result[key] = summary.get(key)
    result.update(_side_figures(plan, monitor, summary))
    # (the plant's monotonic clock: comparable with ours only on the plant's host)
    first_ns = summary.get('first_publish_mono_ns') if only != 'control' else None
    result['first_sample_s'] = (first_ns * 1e-9 - t_start) if isinstance(first_ns, int) else (
        (sup.t_first - t_start) if sup.t_first is not None else None)
    result.update(_cpu(sup, summary, first_ns))
    result['exit_codes'] = {n: p.returncode for n, p in procs.items()}
    result['died'] = sorted(sup.died)
    result['monitor_errors'] = monitor.errors if monitor is not None else 0
    if monitor is not None and monitor.first_error:
        result['monitor_first_error'] = monitor.first_error
    if launcher is not None:
        result['launcher'] = launcher.mode
        result['launcher_warm_up_s'] = launcher.warm_s
        if launcher.fallback:
            result['launcher_fallback'] = launcher.fallback
    return result


def _cpu_window_start(sup: Supervision, first_ns: Any) -> tuple[float | None, dict]:
    """Where the CPU window starts: the last snapshot at or before the plant's first publish
    (``first_publish_mono_ns``, same host), else the one where ``eha run`` first saw a sample.
    A short run can end before its first ``/diagnostics`` arrive: the plant's time still
    places the window."""
    if isinstance(first_ns, int) and sup.cpu_trace:
        before = [s for s in sup.cpu_trace if s[0] <= first_ns * 1e-9]
        return before[-1] if before else sup.cpu_trace[0]
    return sup.t_first, sup.cpu_first


def _cpu(sup: Supervision, summary: dict[str, Any], first_ns: Any) -> dict[str, Any]:
    """CPU of every process from the first sample (``first_ns``: the plant's first publish on
    this host's monotonic clock, None from another host) to the loop's end, % of one core;
    the sim measures its own window (it may have exited before ``eha run`` looked)."""
    t0, cpu0 = _cpu_window_start(sup, first_ns)
    wall = (sup.t_end - t0) if t0 is not None and sup.t_end else None
    per: dict[str, float | None] = {}
    for n, c in sup.cpu_end.items():
        c0 = cpu0.get(n)
        per[n] = (100.0 * (c - c0) / wall if c is not None and c0 is not None and wall
                  and wall > 0 else None)
    own = summary.get('cpu_percent')
    if isinstance(own, (int, float)) and 'eha_sim' in per:
        per['eha_sim'] = float(own)
    known = [v for v in per.values() if v is not None]
    return {'cpu_percent': per, 'cpu_percent_total': sum(known) if known else None,
            'wall_s': wall}


def _report_metrics(path: str | None) -> dict[str, Any]:
    if not path:
        return {'samples': 0, 'stable': False}
    try:
        report = json.loads(Path(path).read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {'samples': 0, 'stable': False}
    keep = ('rms_e1_m', 'max_abs_e1_m', 'peak_abs_u_A', 'rms_u_A', 'saturation_s',
            'mL_settle_s', 'mL_error_mean_N', 'mL_error_std_N', 'stable', 'samples',
            'duration_s', 'bag_complete', 'missing_by_topic', 'recorder_lag_s')
    return {k: report.get(k) for k in keep if k in report}


def _monitor_metrics(monitor: Monitor, values: dict[str, dict[str, Any]], duration: float,
                     rate: float) -> dict[str, Any]:
    import numpy as np

    from eha_control.core.metrics import compute_metrics

    a = monitor.arrays()
    if not a:
        return {'samples': 0, 'stable': False}
    t = a['k'] * (1.0 / rate)
    diverged = not bool(np.all(np.isfinite(a['x1'])) and np.all(np.abs(a['x1']) < 1.0))
    return compute_metrics(
        t=t, x1=a['x1'], x1d=a['x1d'], u=a['u'], mL=a['mL'], mL_hat=a['mL_hat'],
        i_max=min(values['eha_controller']['i_max'], values['eha_sim']['i_max']),
        position_limit=values['eha_sim']['position_range'] / 2.0,
        diverged=diverged, duration=duration)


def _us(v: Any) -> str:
    return '-' if v is None else f'{v * 1e6:.0f}'


# ---------------------------------------------------------------------------------- main
def _prepare(plan: RunPlan, opts: argparse.Namespace, err: Any) -> bool:
    """The run's domain, log folder and summary file; its first progress line.  True if the
    logs are the user's (``--log-dir``: kept)."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if not os.environ.get('ROS_DOMAIN_ID'):
        os.environ['ROS_DOMAIN_ID'] = str(choose_domain_id())
    plan.domain = int(os.environ['ROS_DOMAIN_ID'])
    keep_logs = opts.log_dir is not None
    plan.log_dir = Path(opts.log_dir) if keep_logs else Path(tempfile.mkdtemp(prefix='eha_run_'))
    plan.log_dir.mkdir(parents=True, exist_ok=True)
    plan.summary_file = plan.log_dir / 'sim_summary.json'
    plan.summary_file.unlink(missing_ok=True)
    t = plan.timing
    prio = 0 if plan.lockstep else opts.realtime_priority
    print(f'eha run: {opts.mode}, {_side_text(opts)}'
          f'{" (one process)" if opts.one_process else ""}, {opts.duration:g} s, '
          f'{t.batch} samples per message, deadline {t.delay}, horizon {t.horizon}, '
          f'real-time priority {f"SCHED_FIFO {prio}" if prio else "off"}, params '
          f'{plan.params_file}, ROS_DOMAIN_ID={plan.domain}, logs {plan.log_dir}', file=err)
    if plan.bag is not None:
        print(f'eha run: recording to {plan.bag}', file=err)
    return keep_logs


def _print_final(status: str, result: dict[str, Any], err: Any) -> None:
    """The run's last progress line: its samples by source, RMS, rate, RTT, CPU."""
    rms = result.get('rms_e1_m')
    print(f'eha run: {status}: {result.get("samples_published")} of '
          f'{result["samples_planned"]} samples published ({result.get("samples_fresh")} fresh, '
          f'{result.get("samples_buffered")} buffered, {result.get("samples_uncovered")} '
          f'uncovered), RMS e1 {"-" if rms is None else f"{rms * 1e3:.4f} mm"}, rate '
          f'{result.get("rate_hz") or 0:.1f} samples/s, RTT p50/p99 '
          f'{_us(result.get("rtt_p50_s"))}/{_us(result.get("rtt_p99_s"))} us, CPU total '
          f'{result.get("cpu_percent_total") or 0:.0f} %', file=err)


def main(argv: list[str] | None = None) -> int:
    """``eha run``: resolve, launch, supervise, summarise."""
    opts = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        plan = resolve(opts)
    except UsageError as exc:
        print(f'eha run: {exc}', file=err)
        return 2
    t_start = time.monotonic()
    for w in plan.warnings:
        print(f'eha run: warning: {w}', file=err)
    if getattr(opts, 'only', None):
        why = _side_environment()
        if why:
            print(f'eha run: {why}', file=err)
            return 2
    keep_logs = _prepare(plan, opts, err)

    def on_term(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt  # SIGTERM/SIGHUP: stop the nodes as for Ctrl-C

    old_handlers = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGHUP)}
    launcher = Launcher(plan.params_file, fork=not opts.exec)
    monitor: Monitor | None = None
    procs: dict[str, Proc] = {}
    logs: dict[str, Any] = {}
    sup = Supervision(status='interrupted')
    try:
        procs, logs = launch(plan, launcher)
        # kill -USR1: this process's Python stacks on stderr, and it runs on (as the nodes);
        # registered after the nodes are forked, so none inherits it
        faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
        # the monitor after the launch: its DDS participant starts threads, and the node
        # processes are forked from this one (it starts while they build their nodes)
        only = getattr(opts, 'only', None)
        monitor = Monitor(plan.domain, plan.rate,
                          series=plan.bag is None and only != 'plant', handshake=True,
                          manage=None if only == 'control' else 'eha_sim')
        gc.collect()
        gc.freeze()  # the monitor thread shares this interpreter: no multi-ms full collections
        sup = supervise(plan, procs, monitor, t_start)
    except KeyboardInterrupt:
        sup.t_end = time.monotonic()
    finally:
        # a complete run that the monitor holds whole: its readers go first (the monitor
        # here, the recorder once it drained), so the plant's wait for their acknowledgement
        # of its last samples ends with them, not at its writers' next heartbeat
        drained = sup.status == 'complete' and sup.caught_up and monitor is not None
        if (sup.status != 'complete' and monitor is not None and monitor.lifecycle is not None
                and monitor.lifecycle.state == 'active'):
            # an unfinished run: 0 A first, latched, then the processes go (a finished one
            # is safe already: the plant's own exit)
            ok = monitor.lifecycle.deactivate()
            print('eha run: lifecycle: eha_sim '
                  + ('deactivated (0 A)' if ok else 'did not answer deactivate'), file=err)
        if drained:
            monitor.close()
        stop_processes(procs, finished=sup.status == 'complete', readers_done=drained)
        for f in logs.values():
            f.close()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
    try:
        result = summarise(plan, procs, monitor, sup, t_start, launcher)
    finally:
        if monitor is not None:
            monitor.close()
    failed = {n: c for n, c in result['exit_codes'].items() if c != 0}
    for n in failed:
        print(f'eha run: {n} exited with code {failed[n]}; its log ends with:\n'
              f'{log_tail(plan.log_dir / f"{n}.log")}', file=err)
    if opts.json:
        print(json.dumps(result, indent=1))
    _print_final(sup.status, result, err)
    if sup.status == 'complete' and not failed and not keep_logs:
        shutil.rmtree(plan.log_dir, ignore_errors=True)
    if failed or sup.status in ('node failed', 'timeout', 'stalled', 'incomplete', 'no start'):
        return 1
    if sup.status == 'interrupted':
        return 130
    return 0


# --------------------------------------------------------------------- one side (issue 13)
#: the processes of each side of ``--only`` (the plant side's emulator is its device)
SIDES = {'plant': frozenset({'eha_sim', 'eha_emulator'}),
         'control': frozenset({'eha_controller', 'eha_reference', 'eha_recorder'})}


def add_side_arguments(ap: argparse.ArgumentParser) -> None:
    """``--only plant|control`` and ``--readers``."""
    g = ap.add_argument_group('two hosts (docs/two_hosts.md)')
    g.add_argument('--only', choices=tuple(SIDES), default=None,
                   help='start one side only: plant (the sim, or with --plant emulator the '
                   'driver node and the emulator) or control (the controller, the reference '
                   'and, unless --no-record, the recorder).  Both hosts need the same '
                   'ROS_DOMAIN_ID (required here), --duration, --mode and params; discovery '
                   'defaults to ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET')
    g.add_argument('--readers', type=int, default=1, metavar='N',
                   help='--only plant: publish sample 0 once N sim/ground_truth subscriptions '
                   "have matched (the control side's recorder, or its monitor with "
                   "--no-record: 1, the default; 0: do not wait)")


def _check_side(opts: argparse.Namespace) -> None:
    only = getattr(opts, 'only', None)
    if only is None:
        return
    if opts.one_process:
        msg = f'--one-process runs both sides in one process; it cannot go with --only {only}'
        raise UsageError(msg)
    if not 0 <= opts.readers <= 100:
        msg = f'--readers must be in [0, 100], got {opts.readers}'
        raise UsageError(msg)


def side_specs(specs: list[Any], only: str | None) -> list[Any]:
    """The processes of one side (all of them for ``None``)."""
    return specs if only is None else [s for s in specs if s.name in SIDES[only]]


def _side_environment() -> str:
    """``--only``: the two hosts must meet: an explicit ROS_DOMAIN_ID, discovery beyond
    localhost unless set.  '' or why not."""
    if not os.environ.get('ROS_DOMAIN_ID'):
        return ('--only: set ROS_DOMAIN_ID, the same on both hosts (eha run picks a free one '
                'only when it starts both sides itself)')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')
    return ''


def _side_text(opts: argparse.Namespace) -> str:
    only = getattr(opts, 'only', None)
    if only is None:
        return f'plant {opts.plant}'
    peers = os.environ.get('ROS_STATIC_PEERS', '')
    net = (f'discovery {os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")}'
           + (f', static peers {peers}' if peers else ''))
    return (f'only the plant side ({opts.plant})' if only == 'plant' else
            'only the control side') + f', {net}'


def _run_over(plan: RunPlan, monitor: Monitor) -> bool:
    """The run's end: the sim's summary file, or on the control side the plant's
    ``/diagnostics`` saying it is done."""
    if getattr(plan.opts, 'only', None) == 'control':
        return monitor.diag().get('done') == 'True'
    return plan.summary_file.exists()


def _diag_value(text: str) -> Any:
    """A ``/diagnostics`` value (a string) back as the JSON value it was."""
    if text in ('True', 'False'):
        return text == 'True'
    if text == 'None':
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _plant_summary(plan: RunPlan, monitor: Monitor) -> dict[str, Any]:
    """The plant's summary: its file, or on the control side its last ``/diagnostics``."""
    if getattr(plan.opts, 'only', None) == 'control':
        return {k: _diag_value(v) for k, v in monitor.diag().items()}
    return _summary(plan.summary_file)


def _plant_side_metrics() -> dict[str, Any]:
    """The plant side knows no reference: no tracking metrics."""
    return {'rms_e1_m': None, 'max_abs_e1_m': None, 'stable': None, 'samples': None}


def _side_figures(plan: RunPlan, monitor: Monitor, summary: dict[str, Any]) -> dict[str, Any]:
    """What each side adds to the result: which side, the plant's safety counters, and on
    the control side the controller's ``/diagnostics``."""
    only = getattr(plan.opts, 'only', None)
    out: dict[str, Any] = {'side': only or 'both'}
    for key, value in summary.items():  # the plant's refusals by kind, its commander
        if key.startswith(('rejected_', 'commander_')):
            out[key] = value
    if only == 'control':
        out['plant_figures_from'] = '/diagnostics' if summary else None
    if only != 'plant':
        out['controller'] = {k: _diag_value(v) for k, v in monitor.diag('eha_controller').items()}
        out['reference'] = {k: _diag_value(v) for k, v in monitor.diag('eha_reference').items()}
    return out


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
