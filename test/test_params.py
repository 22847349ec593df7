"""Bad parameters stop `eha sim` with a message naming the parameter, its file and its range."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from eha_control.params import ParamError, check, config_path, load_params, parse_override


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / 'bad.yaml'
    p.write_text(text, encoding='utf-8')
    return p


def eha_sim(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'sim', '--duration', '0.05',
                           *args], capture_output=True, text=True, timeout=60, check=False)


@pytest.mark.parametrize('section,line,name,expect', [
    ('eha_controller', 'K1: -5.0', 'eha_controller.K1', 'out of range: expected float in (0, inf]'),
    ('eha_controller', 'mu: 2', 'eha_controller.mu', 'odd integer'),
    ('eha_sim', 'Ps: 0.0', 'eha_sim.Ps', 'out of range'),
    ('eha_sim', 'Pss: 1.0e+7', 'eha_sim.Pss', 'unknown parameter'),
    ('eha_controller', 'K2: 3000', 'eha_controller.K2', 'wrong type: expected float in (0, inf] '
                                                        '(write 3000.0)'),
    ('eha_reference', 'profile: ramp', 'eha_reference.profile', "one of 'sine'"),
])
def test_bad_file_exits_2_naming_parameter_file_and_range(tmp_path: Path, section: str,
                                                           line: str, name: str,
                                                           expect: str) -> None:
    path = write(tmp_path, f'{section}:\n  ros__parameters:\n    {line}\n')
    proc = eha_sim('--params', str(path))
    assert proc.returncode == 2, proc.stderr
    assert name in proc.stderr and str(path) in proc.stderr and expect in proc.stderr, proc.stderr


def test_bad_override_exits_2() -> None:
    proc = eha_sim('--set', 'eha_controller.Ka=-1.0')
    assert proc.returncode == 2
    assert 'eha_controller.Ka' in proc.stderr and '(0, inf]' in proc.stderr


def test_shared_section_and_precedence(tmp_path: Path) -> None:
    path = write(tmp_path, "/**:\n  ros__parameters:\n    rate_hz: 2000.0\n"
                           "eha_sim:\n  ros__parameters:\n    rate_hz: 4000.0\n")
    params = load_params(path)
    assert params['eha_sim']['rate_hz'] == 4000.0
    assert params['eha_controller']['rate_hz'] == 2000.0


def test_yaml_exponent_without_sign_is_a_float(tmp_path: Path) -> None:
    """rcl's parser reads 3.2569e10 as a double; so must we (PyYAML alone reads a string)."""
    path = write(tmp_path, 'eha_sim:\n  ros__parameters:\n    alpha: 3.2569e10\n')
    assert load_params(path)['eha_sim']['alpha'] == 3.2569e10


def test_check_guards_live_values() -> None:
    assert check('eha_controller', 'pole_real', 30.0) == 30.0
    with pytest.raises(ParamError, match='pole_real'):
        check('eha_controller', 'pole_real', 0.0)
    with pytest.raises(ParamError, match='true or false'):
        check('eha_sim', 'noise', 1)


def test_override_parses_by_type() -> None:
    params = load_params(config_path('eha.yaml'))
    parse_override('eha_sim.noise=off', params)
    parse_override('eha_controller.mu=3', params)
    assert params['eha_sim']['noise'] is False and params['eha_controller']['mu'] == 3
    with pytest.raises(ParamError, match='NODE.PARAM=VALUE'):
        parse_override('K1=3.0', params)


def test_node_local_parameters_in_a_params_file_are_checked_not_rejected(tmp_path: Path) -> None:
    """One params file configures every node: the nodes' own parameters (safety limits,
    scheduling, the reference stride) and ROS's ``use_sim_time`` pass the same checks as
    the nodes make, and are not mistaken for unknown names."""
    f = tmp_path / 'p.yaml'
    f.write_text('eha_sim:\n  ros__parameters:\n    command_timeout: 0.01\n'
                 '    realtime_priority: 50\n    summary_file: ""\n    use_sim_time: true\n'
                 'eha_controller:\n  ros__parameters:\n    clock_tolerance: 0.1\n'
                 'eha_reference:\n  ros__parameters:\n    publish_every: 5\n', encoding='utf-8')
    values = load_params(f)
    assert 'command_timeout' not in values['eha_sim']  # the nodes read them from the file
    f.write_text('eha_sim:\n  ros__parameters:\n    realtime_priority: 120\n', encoding='utf-8')
    with pytest.raises(ParamError, match=r'eha_sim.realtime_priority = 120 is out of range: '
                                         r'expected integer in \[0, 98\]'):
        load_params(f)
    f.write_text('eha_controller:\n  ros__parameters:\n    state_timeout: 1\n', encoding='utf-8')
    with pytest.raises(ParamError, match=r'wrong type.*write 1.0'):
        load_params(f)


def test_node_local_overrides_only_where_a_node_takes_them() -> None:
    values = load_params(None)
    parse_override('eha_sim.command_timeout=0.01', values, node_local=True)
    parse_override('eha_controller.realtime_priority=30', values, node_local=True)
    assert values['eha_sim']['command_timeout'] == 0.01
    assert values['eha_controller']['realtime_priority'] == 30
    with pytest.raises(ParamError, match='out of range'):
        parse_override('eha_sim.velocity_limit=0.0', values, node_local=True)
    # eha sim has no node to hand them to: refused, saying where they belong
    with pytest.raises(ParamError, match=r'command_timeout is a parameter of the eha_sim '
                                         r'node only'):
        parse_override('eha_sim.command_timeout=0.01', values)
    with pytest.raises(ParamError, match='unknown parameter eha_reference.realtime_priority'):
        parse_override('eha_reference.realtime_priority=3', values, node_local=True)


def test_eha_run_refuses_the_values_it_sets_itself() -> None:
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'run', '--set',
                        'eha_sim.duration=3.0'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and 'set by eha run itself (use --duration)' in r.stderr, r.stderr
    r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'run', '--delay', '0'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and '--delay must be an integer in [1, 20]' in r.stderr, r.stderr
