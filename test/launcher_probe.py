"""Drives ``eha_control.cli.launcher`` as ``eha run`` does, in a process of its own (the
launcher must be the one that imports rclpy), and prints what it saw as one JSON object:

    python test/launcher_probe.py contract|nodes|fallback LOG_DIR

* ``contract``: stand-in nodes (test/launcher_child.py): exit codes, logs, SIGKILL, SIGINT;
* ``nodes``: real node processes (needs ROS_DOMAIN_ID): SIGINT stops a forked reference
  node with exit 0, SIGKILL is seen by ``poll()``, a plant with a bad parameter exits 2;
* ``fallback``: ``EHA_RUN_EXEC=1`` and a running Python thread start by exec.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
for p in (str(REPO), str(HERE)):
    if p not in sys.path:
        sys.path.insert(0, p)
# (exec'd children find launcher_child too)
os.environ['PYTHONPATH'] = os.pathsep.join([str(REPO), str(HERE), os.environ.get('PYTHONPATH', '')])

from eha_control.cli.main import ENV  # noqa: E402

os.environ.update(ENV['run'])  # before numpy is imported: no OpenBLAS threads (as eha run)

from eha_control.cli.bringup import ProcessSpec  # noqa: E402
from eha_control.cli.launcher import ForkedProcess, Launcher  # noqa: E402

PARAMS = REPO / 'config' / 'eha.yaml'


def child(name: str, *args: str) -> ProcessSpec:
    return ProcessSpec(name, 'no_such_console_script', 'launcher_child', list(args), ros=False)


def wait_for(path: Path, text: str, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in path.read_text(encoding='utf-8', errors='replace'):
            return True
        time.sleep(0.02)
    return False


def start(launcher: Launcher, spec: ProcessSpec, log_dir: Path) -> tuple[Any, Path]:
    path = log_dir / f'{spec.name}.log'
    with path.open('wb') as out:
        proc = launcher.start(spec, out)
    return proc, path


def contract(log_dir: Path) -> dict[str, Any]:
    launcher = Launcher(PARAMS)
    specs = {'report': child('report', 'report', '3'), 'raise': child('raise', 'raise'),
             'sysexit': child('sysexit', 'sysexit', 'bad thing'),
             'killed': child('killed', 'sleep'), 'interrupted': child('interrupted', 'sleep')}
    launcher.warm_up({s.module for s in specs.values()})
    out: dict[str, Any] = {'mode': launcher.mode, 'fallback': launcher.fallback,
                           'parent_pid': os.getpid()}
    procs = {n: start(launcher, s, log_dir) for n, s in specs.items()}
    out['forked'] = {n: isinstance(p, ForkedProcess) for n, (p, _) in procs.items()}
    for n in ('killed', 'interrupted'):
        p, log = procs[n]
        out[f'{n}_started'] = wait_for(log, 'sleeping')
        out[f'{n}_poll_running'] = p.poll()
        p.send_signal(signal.SIGKILL if n == 'killed' else signal.SIGINT)
        end = time.monotonic() + 10
        while p.poll() is None and time.monotonic() < end:
            time.sleep(0.01)
    out['codes'] = {n: p.wait(20) for n, (p, _) in procs.items()}
    out['logs'] = {n: log.read_text(encoding='utf-8', errors='replace')
                   for n, (_, log) in procs.items()}
    p, _ = procs['report']
    p.send_signal(signal.SIGTERM)  # (reaped: a no-op, not an error)
    out['report_args'] = p.args
    return out


def nodes(log_dir: Path) -> dict[str, Any]:
    launcher = Launcher(PARAMS)
    ref = ProcessSpec('eha_reference', 'eha_reference_node', 'eha_control.ros.reference_node',
                      ['-p', 'eha_reference:use_sim_time:=false'])
    bad = ProcessSpec('eha_sim', 'eha_sim_node', 'eha_sim.ros.sim_node',
                      ['-p', 'eha_sim:use_sim_time:=false', '-p', 'eha_sim:safe_current:=1.0'])
    launcher.warm_up([ref.module, bad.module])
    out: dict[str, Any] = {'mode': launcher.mode, 'fallback': launcher.fallback}
    p, log = start(launcher, ref, log_dir)
    out['forked'] = isinstance(p, ForkedProcess)
    out['started'] = wait_for(log, 'realtime: profile')
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    out['sigint_code'] = p.wait(15)
    out['sigint_s'] = time.monotonic() - t0
    out['sigint_log'] = log.read_text(encoding='utf-8', errors='replace')
    (log_dir / 'first').mkdir()
    p, log = start(launcher, ref, log_dir / 'first')
    out['killed_started'] = wait_for(log, 'realtime: profile')
    p.send_signal(signal.SIGKILL)
    end = time.monotonic() + 10
    while p.poll() is None and time.monotonic() < end:
        time.sleep(0.01)
    out['sigkill_code'] = p.returncode
    p, log = start(launcher, bad, log_dir)
    out['bad_code'] = p.wait(30)
    out['bad_log'] = log.read_text(encoding='utf-8', errors='replace')
    return out


def fallback(log_dir: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    os.environ['EHA_RUN_EXEC'] = '1'
    asked = Launcher(PARAMS)
    asked.warm_up(['launcher_child'])
    p, log = start(asked, child('asked', 'report', '4'), log_dir)
    out['asked'] = {'mode': asked.mode, 'fallback': asked.fallback, 'code': p.wait(30),
                    'forked': isinstance(p, ForkedProcess), 'log': log.read_text()}
    del os.environ['EHA_RUN_EXEC']
    stop = threading.Event()
    t = threading.Thread(target=stop.wait, daemon=True)
    t.start()
    auto = Launcher(PARAMS)
    auto.warm_up(['launcher_child'])
    p, log = start(auto, child('auto', 'report', '5'), log_dir)
    out['auto'] = {'mode': auto.mode, 'fallback': auto.fallback, 'code': p.wait(30),
                   'forked': isinstance(p, ForkedProcess), 'log': log.read_text()}
    stop.set()
    t.join()
    return out


if __name__ == '__main__':
    scenario, log_dir = sys.argv[1], Path(sys.argv[2])
    log_dir.mkdir(parents=True, exist_ok=True)
    result = {'contract': contract, 'nodes': nodes, 'fallback': fallback}[scenario](log_dir)
    print(json.dumps(result))
