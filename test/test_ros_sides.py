"""``eha run --only control`` beside a plant node started on its own (issue 13).

A plant started by itself with ``duration`` (``eha_sim_node -p duration:=1.0``, as on an
actuator's computer) ends by itself once its run is complete: exit code 0, no signal sent,
within a few seconds of its summary (it waits for its readers' acknowledgements, 3.5 s at most
in all).  It starts with the start-up handshake, as ``plant.launch.xml`` and ``eha run --only
plant`` start it: without it sample 0 waits for one reader only, and once, in a fresh-clone
CI run, the 1 s run ended without a command accepted.

The control side's ``eha run --only control`` ends when the plant's ``/diagnostics`` say the
run is done, and reports what that side knows: the plant's figures from those
``/diagnostics``, the controller's and the reference's, and the monitor's metrics.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from two_hosts_util import REPO, NodeProc, claim_domain, eha, side_env

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_a_plant_alone_ends_with_its_run_and_the_control_side_with_it(tmp_path: Path):
    summary = tmp_path / 'summary.json'
    with claim_domain() as domain:
        env = side_env(domain)
        sim = NodeProc('eha_sim.ros.sim_node',
                       ['--ros-args', '--params-file', str(REPO / 'config' / 'eha.yaml'),
                        '-p', 'duration:=1.0', '-p', f'summary_file:={summary}',
                        '-p', 'wait_for_subscribers:=1', '-p', 'wait_for_readers:=0'], env,
                       tmp_path / 'sim.log')
        control = subprocess.Popen(
            eha('run', '--only', 'control', '--duration', '1', '--no-record', '--json'),
            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            end = time.monotonic() + 90.0
            while not summary.exists() and time.monotonic() < end and sim.proc.poll() is None:
                time.sleep(0.05)
            assert summary.exists(), sim.output()[-3000:]
            t_done = time.monotonic()
            code = sim.proc.wait(20.0)  # nobody stops it: it must end by itself
            exit_after = time.monotonic() - t_done
            out, err = control.communicate(timeout=60.0)
        finally:
            sim_code = sim.stop()
            if control.poll() is None:
                control.kill()
                control.wait(10)
    log = sim.output()
    print({'plant_exit_after_summary_s': round(exit_after, 3), 'code': code})
    assert code == 0 == sim_code, log[-3000:]
    assert 'run complete' in log
    assert exit_after < 10.0, log[-3000:]
    assert control.returncode == 0, err[-3000:]
    m = json.loads(out)
    s = json.loads(summary.read_text())
    assert m['side'] == 'control' and m['status'] == 'complete', m
    assert m['plant_figures_from'] == '/diagnostics'
    # the plant's figures as its last /diagnostics carried them: its own summary's
    for key in ('samples_published', 'samples_uncovered', 'rtt_p50_s', 'rejected_total',
                'commander_session'):
        assert m[key] == s[key], (key, m[key], s[key])
    assert m['samples_published'] == 1001
    assert m['controller']['session'] == s['commander_session']
    assert m['controller']['messages'] > 0 and m['reference']['previews'] > 0
    assert m['rms_e1_m'] is not None  # the monitor's metrics (--no-record)
    assert m['first_sample_s'] is not None and m['exit_codes'].keys() == {
        'eha_controller', 'eha_reference'}
