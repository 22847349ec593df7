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
    return subprocess.run([sys.executable, '-m', 'eha_control.cli', 'sim', '--duration', '0.05',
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
