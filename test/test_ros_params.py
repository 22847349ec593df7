"""Parameter validation in the nodes: a bad file or value stops the node at start-up with a
message naming the parameter, the file and the allowed range (non-zero exit); live changes
go through the same check."""

from __future__ import annotations

import subprocess
import time

import pytest

from ros_util import (PAPER, REPO, Listener, NodeProcess, eha_run_cmd,
                      params_with, ros_env, write_params)

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros



def _run_until_exit(name, args, tmp_path, domain, timeout=30.0):
    p = NodeProcess(name, args, domain, tmp_path)
    code = p.wait(timeout)
    out = p.output()
    if code is None:
        p.stop()
    return code, out


@pytest.mark.parametrize('node,param,bad,expect', [
    ('eha_controller', 'K1', -5.0, '(0, inf]'),
    ('eha_sim', 'load_case', 3, '[1, 2]'),
    ('eha_reference', 'profile', 'ramp', "'sine'"),
])
def test_bad_value_in_file_stops_the_node(tmp_path, node, param, bad, expect, domain):
    values = params_with(())
    values[node][param] = bad
    pf = write_params(tmp_path / 'bad.yaml', values)
    code, out = _run_until_exit(node, ['--ros-args', '--params-file', str(pf)], tmp_path,
                                domain)
    assert code not in (None, 0), out
    assert f'{node}.{param}' in out and str(pf) in out and expect in out, out


def test_wrong_type_in_file_says_how_to_fix_it(tmp_path, domain):
    text = PAPER.read_text().replace('K1: 200.0', 'K1: 200')
    pf = tmp_path / 'int.yaml'
    pf.write_text(text)
    code, out = _run_until_exit('eha_controller', ['--ros-args', '--params-file', str(pf)],
                                tmp_path, domain)
    assert code not in (None, 0)
    assert 'eha_controller.K1' in out and 'write 200.0' in out, out


def test_bad_command_line_value_names_it(tmp_path, domain):
    code, out = _run_until_exit('eha_sim', ['--ros-args', '--params-file', str(PAPER), '-p',
                                            'eha_sim:max_step:=0.5'], tmp_path, domain)
    assert code not in (None, 0)
    assert 'eha_sim.max_step' in out and '-p eha_sim:max_step:=0.5' in out, out


def test_live_changes_are_checked(tmp_path, domain):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    p = NodeProcess('eha_controller', ['--ros-args', '--params-file', str(PAPER)], domain,
                    tmp_path)
    try:
        with Listener(domain, []) as lis:
            cli = lis.node.create_client(SetParameters, '/eha_controller/set_parameters')
            assert cli.wait_for_service(timeout_sec=30.0), p.output()

            def set_(name, value):
                req = SetParameters.Request(
                    parameters=[Parameter(name, value=value).to_parameter_msg()])
                fut = cli.call_async(req)
                end = time.monotonic() + 20.0
                while not fut.done() and time.monotonic() < end:
                    time.sleep(0.05)
                return fut.result().results[0]

            bad = set_('K1', -1.0)  # rclpy's descriptor range rejects it first
            assert not bad.successful and 'K1' in bad.reason
            bad = set_('K1', 0.0)  # inside the descriptor's closed range: params.check says no
            assert not bad.successful and 'eha_controller.K1' in bad.reason
            assert '(0, inf]' in bad.reason
            assert not set_('design', 'pid').successful
            assert not set_('rate_hz', 500.0).successful  # read only
            assert set_('K1', 150.0).successful
    finally:
        assert p.stop() == 0, p.output()


def test_bringup_rejects_a_bad_set_before_starting_anything(domain):
    t0 = time.monotonic()
    r = subprocess.run(eha_run_cmd('--params', str(PAPER), '--set', 'eha_controller.K1=-3.0'),
                       env=ros_env(domain), cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert 'eha_controller.K1' in r.stderr and '(0, inf]' in r.stderr
    assert time.monotonic() - t0 < 30


def test_a_section_for_no_node_of_the_package_is_a_start_up_warning(tmp_path, domain):
    """ROS applies the sections that match a node and ignores the rest: a misspelt section
    would run the defaults unseen, so the nodes say so (and run: a robot's params file may
    hold other packages' nodes too; the `eha` commands refuse such a file)."""
    text = PAPER.read_text().replace('\neha_reference:', '\neha_refrence:')
    pf = tmp_path / 'typo.yaml'
    pf.write_text(text + 'robot_state_publisher:\n  ros__parameters:\n'
                  '    publish_frequency: 50.0\n')
    p = NodeProcess('eha_reference', ['--ros-args', '--params-file', str(pf)], domain, tmp_path)
    try:
        end = time.monotonic() + 30.0
        while time.monotonic() < end and 'robot_state_publisher is no node' not in p.output():
            assert p.proc.poll() is None, p.output()
            time.sleep(0.1)
        out = p.output()
        assert (f'{pf}: eha_refrence is no node of eha_joint; did you mean eha_reference? '
                '(ROS ignores that section)') in out, out
        assert f'{pf}: robot_state_publisher is no node of eha_joint' in out, out
        assert 'WARN' in out, out
        assert p.proc.poll() is None, out  # a warning: the node runs on
    finally:
        p.stop()
