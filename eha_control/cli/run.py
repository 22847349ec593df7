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
import time
from pathlib import Path
from typing import Any

from eha_control import params as P
from eha_control.cli.bringup import (PLANT_PROCESSES, RUN_OWNED, choose_domain_id, cpu_now,
                                     cpu_seconds, die_with_parent, free_udp_port, log_tail,
                                     process_specs, stop_processes)
from eha_control.ros.monitor import Monitor
from eha_control.params.node_local import REALTIME_PRIORITY

__all__ = ['Monitor', 'ProcessSpec', 'build_parser', 'choose_domain_id', 'main',
           'process_specs', 'ros_arg']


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
    from eha_control.cli import recording  # --- eha_recorder (issue 4): --bag DIR, --no-record

    recording.add_arguments(ap)
    return ap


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
            if key in RUN_OWNED:
                print(f'eha run: --set {s}: {key} is set by eha run itself '
                      f'({RUN_OWNED[key]})', file=err)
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
    from eha_control.cli import recording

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
                          plant=opts.plant, device_port=free_udp_port(),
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
                                             preexec_fn=die_with_parent)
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
                cpu, wall = cpu_now(procs), time.monotonic() - (t_first or t_start)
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
                cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
                cpu0['eha_run'] = cpu_seconds(os.getpid())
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
            cpu, wall = cpu_now(procs), time.monotonic() - (t_first or t_start)
        stop_processes(procs)
        for f in logs.values():
            f.close()
        monitor.close()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)

    codes = {n: p.returncode for n, p in procs.items()}
    failed = {n: c for n, c in codes.items() if c != 0}
    for n in failed:
        print(f'eha run: {n} exited with code {codes[n]}; its log ends with:\n'
              f'{log_tail(log_dir / f"{n}.log")}', file=err)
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

    from eha_control.core.metrics import compute_metrics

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
