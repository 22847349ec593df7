"""Clean shutdown: SIGINT ends every node quickly with exit code 0, and ``eha run`` stops its
nodes (SIGINT, SIGTERM, SIGKILL) when it is interrupted."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from pathlib import Path

import pytest

from ros_util import (MODULES, REPO, STABLE_SETS, Listener, eha_run_cmd,
                      params_with, ros_env, start_nodes, write_params)

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros


def test_sigint_while_running_exits_zero_quickly(tmp_path, domain):
    pf = write_params(tmp_path / 'p.yaml', params_with(STABLE_SETS))
    with Listener(domain, []):  # a ground-truth-free listener: the sim starts on its own
        procs = start_nodes(MODULES, domain, pf, tmp_path, lockstep=False)
        try:
            time.sleep(4.0)
            alive = {n: p.proc.poll() is None for n, p in procs.items()}
            t0 = time.monotonic()
            for p in procs.values():
                p.proc.send_signal(signal.SIGINT)
            codes = {n: p.wait(10.0) for n, p in procs.items()}
            took = time.monotonic() - t0
        finally:
            for p in procs.values():
                p.stop()
    assert all(alive.values()), {n: p.output()[-1500:] for n, p in procs.items()}
    assert codes == {n: 0 for n in MODULES}, {n: p.output()[-1500:] for n, p in procs.items()}
    assert took < 5.0
    for p in procs.values():
        assert 'FATAL' not in p.output() and 'Traceback' not in p.output(), p.output()


def test_interrupted_bringup_stops_its_nodes(tmp_path, domain):
    pf = write_params(tmp_path / 'p.yaml', params_with(STABLE_SETS))
    proc = subprocess.Popen(eha_run_cmd('--params', str(pf), '--duration', '60',
                                        '--log-dir', str(tmp_path / 'logs')),
                            env=ros_env(domain), cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        seen = ''
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and 'samples/s' not in seen:
            seen += proc.stderr.readline()
        waited = f'{time.monotonic() - t0:.1f} s after the start, progress seen: ' + str(
            'samples/s' in seen)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            # (once, three times in a row in a fresh-clone CI run: eha run printed progress
            # on after the SIGINT) where it is and what its threads block or hold pending,
            # then its Python stacks (faulthandler, SIGUSR1)
            masks = _signal_masks(proc.pid)
            proc.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            proc.kill()
            _out, err = proc.communicate(timeout=10)
            pytest.fail(f'eha run did not end within 30 s of SIGINT (sent {waited}); before '
                        f'it:\n{seen}\n'
                        f'signal masks: {masks}\nafter it:\n{err[-6000:]}')
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, seen + err
    assert 'exited with code' not in err, err  # every node exited 0
    with Listener(domain, []) as lis:
        time.sleep(2.0)
        names = {n for n, _ in lis.node.get_node_names_and_namespaces()}
    assert not names & set(MODULES), names


def _signal_masks(pid: int) -> dict[str, dict[str, str]]:
    """Each thread's blocked and pending signals (/proc), by thread name and id."""
    out = {}
    for st in Path(f'/proc/{pid}/task').glob('*/status'):
        with contextlib.suppress(OSError):
            d = dict(line.split(':\t', 1) for line in st.read_text().splitlines()
                     if ':\t' in line)
            out[f'{d["Name"].strip()}/{st.parent.name}'] = {
                k: d[k].strip() for k in ('SigBlk', 'SigPnd', 'ShdPnd', 'SigCgt') if k in d}
    return out
