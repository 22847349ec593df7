"""One commander at a time (issue 13): a second controller beside the first is refused.

Off localhost any process of the domain can publish ``valve_command``; this Fast DDS has no
DDS-Security.  The plant takes horizons from one controller session (``header.frame_id``)
at a time and refuses, counts (``rejected_foreign_session``) and reports any other until the
holder has been silent for ``command_timeout``; then the next one takes over (the decision:
``eha_sim.plant_loop.PlantLoop.admit``, unit-tested in test_plant_loop.py).

* ``eha run`` with ``eha_sim.session_timeout = 1 s``, and a second ``eha_controller_node``
  (renamed ``eha_controller_b``, its ``controller_state`` remapped away so the run's metrics
  stay the first's) started once the loop runs: the plant keeps the first session to the
  end and refuses every command of the second, so every current applied is the first's.
* the same with the default ``session_timeout`` (= ``command_timeout``, 10 ms): a hand-over
  needs the holder silent that long, so the watchdog has tripped before each one.  On this
  loaded VM a stall of the first controller (or of the plant's own process) of more than
  10 ms does hand the plant over, and back; that is measured here, not prevented.
* the nodes one by one, the first controller stopped while the second runs: the second takes
  the plant after the first's silence, and the plant says so.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from two_hosts_util import REPO, NodeProc, claim_domain, eha, side_env

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.slow]

PARAMS = REPO / 'config' / 'eha.yaml'
CONTROLLER = 'eha_control.ros.controller_node'
SECOND = ['--ros-args', '--params-file', str(PARAMS), '-r', '__node:=eha_controller_b',
          '-r', 'controller_state:=intruder/controller_state']


#: ``eha run``'s length: the second controller joins from the loop's first progress line and
#: must discover the reference's writer before it commands.  A node that joins a running
#: domain waits for the others' periodic participant announcements (Fast DDS: every 3 s):
#: measured here, 0.9-1.7 s from its start to its first refused command and once over 2.9 s
#: (the end of a 5 s run: no command, the test failed); with announcements every 0.5 s it
#: was 0.06-0.5 s (15 runs each beside two busy processes, notes in the issue)
DURATION_S = 10.0


def _with_second(tmp_path: Path, *sets: str) -> tuple[dict, str]:
    """``eha run`` (``DURATION_S``) and a second controller from the loop's first progress
    line."""
    duration = DURATION_S
    with claim_domain() as domain:
        env = side_env(domain)
        run = subprocess.Popen(eha('run', '--duration', str(duration), '--no-record', '--json',
                                   '--seed', '3', *sets), env=env, cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        second = None
        err: list[str] = []
        try:
            assert run.stderr is not None
            for line in run.stderr:  # the second controller joins once the loop runs
                err.append(line)
                if 't = ' in line and ' t =   0.000 s' not in line:
                    second = NodeProc(CONTROLLER, SECOND, env, tmp_path / 'second.log')
                    break
            out, rest = run.communicate(timeout=120)
            err.append(rest)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait(10)
            second_out = ''
            if second is not None:
                second.stop()
                second_out = second.output()
    err_text = ''.join(err)
    assert second is not None, err_text[-3000:]
    assert run.returncode == 0, err_text[-3000:]
    m = json.loads(out)
    keys = ('status', 'commander_session', 'commander_changes', 'rejected_total',
            'rejected_foreign_session', 'samples_uncovered', 'watchdog_trips', 'rms_e1_m',
            'stroke_contacts')
    print(json.dumps({k: m.get(k) for k in keys}))
    assert 'session eha_controller_b-' in second_out, second_out[-2000:]
    # (it says what it holds of the reference and how many reference writers it matched)
    assert m.get('rejected_foreign_session', 0) > 0, (m, second_out[-2000:])
    assert m['status'] == 'complete'
    assert m['controller']['session'].startswith('eha_controller-'), m['controller']
    return m, second_out


def test_a_second_controller_is_refused_and_counted(tmp_path: Path):
    m, _ = _with_second(tmp_path, '--set', 'eha_sim.session_timeout=1.0')
    # the second answers every message from about 2 s into the loop (its start and discovery
    # on this VM): hundreds of commands, every one refused; the first holds the plant
    assert m.get('rejected_foreign_session', 0) >= 100, m
    assert m['commander_changes'] == 1 and m['commander_session'] == m['controller']['session']
    assert m['rejected_total'] - m['rejected_foreign_session'] == m.get('rejected_stale', 0), m
    assert m['rms_e1_m'] is not None and m['stroke_contacts'] == 0, m


@pytest.mark.realtime
def test_with_the_default_timeout_a_hand_over_comes_after_a_trip(tmp_path: Path):
    m, _ = _with_second(tmp_path)
    first = m['controller']['session']
    # the second answers every message from about 2 s into the loop (its start and discovery
    # on this VM): hundreds of commands, refused while the first is heard
    assert m.get('rejected_foreign_session', 0) >= 100, m
    # a hand-over needs the holder silent for command_timeout: the watchdog tripped then
    assert m['commander_changes'] >= 1
    assert m['commander_changes'] - 1 <= m['watchdog_trips'], m
    if m['commander_changes'] == 1:
        assert m['commander_session'] == first, m
    assert m['rejected_total'] - m['rejected_foreign_session'] == m.get('rejected_stale', 0), m
    assert m['rms_e1_m'] is not None and m['stroke_contacts'] == 0, m


def test_a_silent_commander_hands_over(tmp_path: Path):
    """The first controller stops; 10 ms (command_timeout) later the second takes over."""
    summary = tmp_path / 'summary.json'
    # 10 s: the second controller must start (imports, discovery) while the run goes on,
    # which took over 4.5 s in a whole-suite run here.  The first three start with the
    # handshake on, as ``eha run`` starts them: the loop starts once the first controller
    # has matched the reference's writer (without it, that took 8 s once in a fresh-clone
    # CI run and left the second 2 s); the second joins without it, as an intruder would
    hs = ['-p', 'wait_for_readers:=0']
    sim_args = ['--ros-args', '--params-file', str(PARAMS), '-p', 'duration:=10.0',
                '-p', f'summary_file:={summary}', *hs]
    with claim_domain() as domain:
        env = side_env(domain)
        procs = {}
        try:
            procs['sim'] = NodeProc('eha_sim.ros.sim_node', sim_args, env, tmp_path / 'sim.log')
            procs['ref'] = NodeProc('eha_control.ros.reference_node',
                                    ['--ros-args', '--params-file', str(PARAMS), *hs], env,
                                    tmp_path / 'ref.log')
            procs['a'] = NodeProc(CONTROLLER, ['--ros-args', '--params-file', str(PARAMS), *hs],
                                  env, tmp_path / 'a.log')
            assert procs['sim'].wait_for('commands from controller session', 60), \
                procs['sim'].output()[-3000:]
            procs['b'] = NodeProc(CONTROLLER, SECOND, env, tmp_path / 'b.log')
            # the second's commands are refused while the first is heard
            assert procs['sim'].wait_for('(foreign_session', 30), (
                procs['sim'].output()[-3000:] + procs['b'].output()[-1500:])
            assert procs['a'].stop() == 0
            assert procs['sim'].wait_for('run complete', 30), procs['sim'].output()[-3000:]
            assert procs['sim'].proc.wait(15) == 0  # (a plant run alone ends by itself)
        finally:
            for p in procs.values():
                p.stop()
    s = json.loads(summary.read_text())
    log = procs['sim'].output()
    print({k: s.get(k) for k in ('commander_session', 'commander_changes',
                                 'rejected_foreign_session', 'samples_uncovered')})
    assert s['commander_changes'] >= 2, s  # (more: hand-overs and back during stalls)
    assert s['commander_session'].startswith('eha_controller_b-'), s
    assert s.get('rejected_foreign_session', 0) > 0, s
    assert "takes over from 'eha_controller-" in log, log[-3000:]
