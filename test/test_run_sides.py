"""``eha run --only``'s usage, without ROS: what each side starts, what it refuses."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from eha_control.cli.bringup import process_specs
from eha_control.cli.run import SIDES, side_specs

REPO = Path(__file__).resolve().parent.parent


def _eha_run(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    e.update(env, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'run', *args],
                          env=e, capture_output=True, text=True, timeout=60, check=False)


def test_each_side_starts_its_processes_only(tmp_path):
    def names(only, **kw):
        specs = process_specs({}, lockstep=False, duration=1.0,
                              summary_file=tmp_path / 's.json', **kw)
        return [s.name for s in side_specs(specs, only)]

    assert names('plant') == ['eha_sim']
    assert names('plant', plant='emulator') == ['eha_emulator', 'eha_sim']
    assert names('control', record=tmp_path / 'bag') == ['eha_controller', 'eha_reference',
                                                         'eha_recorder']
    assert names(None) == ['eha_sim', 'eha_controller', 'eha_reference']
    assert SIDES['plant'].isdisjoint(SIDES['control'])
    # the plant side waits for --readers ground-truth subscriptions from the other host
    specs = process_specs({}, lockstep=False, duration=1.0, summary_file=tmp_path / 's.json',
                          monitors=1)
    sim = side_specs(specs, 'plant')[0]
    assert 'eha_sim:wait_for_subscribers:=1' in sim.ros_args


def test_one_side_needs_a_domain_and_its_own_process():
    r = _eha_run('--only', 'plant', '--duration', '1')
    assert r.returncode == 2 and 'ROS_DOMAIN_ID' in r.stderr, r.stderr
    r = _eha_run('--only', 'control', '--one-process', ROS_DOMAIN_ID='101')
    assert r.returncode == 2 and '--one-process' in r.stderr, r.stderr
    r = _eha_run('--only', 'plant', '--readers', '-1', ROS_DOMAIN_ID='101')
    assert r.returncode == 2 and '--readers' in r.stderr, r.stderr
