"""Bad params input never runs silently (issue 15): typos, unreadable and empty files.

Rows 1-3 of the issue's table, and each unreadable params file of its item 3, through the
real command mains in-process (the bags: test_bad_bags.py): one line on stderr naming the file and the section or key, exit
code 2, never a traceback.
"""

from __future__ import annotations

import contextlib
import io
import random
from pathlib import Path
from typing import Any

import pytest

from eha_control import params as P
from eha_control.cli import check as check_cli
from eha_control.cli import run as run_cli
from eha_control.cli import sim as sim_cli

CONFIG = Path(__file__).resolve().parent.parent / 'config'
EHA = (CONFIG / 'eha.yaml').read_text(encoding='utf-8')


def run(main: Any, *argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = int(main(list(argv)) or 0)
    return rc, out.getvalue(), err.getvalue()


def refuses(main: Any, prog: str, *argv: str) -> str:
    """Run a command that must refuse its input; return its one line (without the prog)."""
    rc, out, err = run(main, *argv)
    assert rc == 2, (rc, out, err)
    assert err.count('\n') == 1 and err.startswith(f'{prog}: '), err
    assert 'Traceback' not in err and out == '', (out, err)
    return err[len(prog) + 2:].rstrip('\n')


def params_commands(path: Path) -> list[str]:
    """The one line of every command that takes a params file, for ``path``."""
    return [refuses(sim_cli.main, 'eha sim', '--params', str(path), '--duration', '0.05'),
            refuses(check_cli.main, 'eha check', str(path), '--points', '2'),
            refuses(run_cli.main, 'eha run', '--params', str(path), '--no-record')]


# --------------------------------------------------------------------------- the table rows


def test_row1_misspelt_section_names_the_closest_node(tmp_path: Path) -> None:
    f = tmp_path / 'x.yaml'
    f.write_text(EHA.replace('\neha_controller:', '\neha_controler:'), encoding='utf-8')
    want = f'{f}: eha_controler is no node of eha_joint; did you mean eha_controller?'
    assert params_commands(f) == [want] * 3


def test_row2_empty_file_is_refused_saying_so(tmp_path: Path) -> None:
    for text in ('', '\n\n', '# only a comment\n', '{}\n', '---\n'):
        f = tmp_path / 'empty.yaml'
        f.write_text(text, encoding='utf-8')
        for line in params_commands(f):
            assert line.startswith(f'{f}: empty params file') and 'refused' in line, line


def test_row3_binary_garbage_is_one_line(tmp_path: Path) -> None:
    rng = random.Random(3)
    f = tmp_path / 'garbage.yaml'
    f.write_bytes(bytes(rng.randrange(256) for _ in range(4096)))
    for line in params_commands(f):
        assert line.startswith(f'{f}: a binary file'), line
    f.write_bytes(b'eha_sim:\n  ros__parameters:\n    m: 0.5 \xe9\xff\n')  # Latin-1, no NUL
    for line in params_commands(f):
        assert line == f'{f}: not UTF-8 text (byte 0xe9 at offset 39), not a params YAML'


# ----------------------------------------------------------- item 3: unreadable params files


@pytest.mark.parametrize(('text', 'expect'), [
    ('- eha_sim\n- eha_controller\n', 'expected a mapping of node names to ros__parameters, '
     'got a list'),
    ('42\n', 'expected a mapping of node names to ros__parameters, got a number'),
    ('eha_sim:\n  ros__parameters:\n    m: 0.5\n    m: 0.6\n',
     'line 4: duplicate key eha_sim.m (first at line 3)'),
    ('eha_sim:\n  ros__parameters:\n    m: 0.5\neha_sim:\n  ros__parameters:\n    m: 0.6\n',
     'line 4: duplicate key eha_sim (first at line 1)'),
    ('/**:\n  ros__parameters:\n    rate_hz: 1000.0\n    rate_hz: 2000.0\n',
     'line 4: duplicate key /**.rate_hz (first at line 3)'),
    ('eha_sim:\n  ros__parameters:\n    m: [0.5\n', 'not valid YAML at line 4, column 1: '
     "did not find expected ',' or ']' (while parsing a flow sequence)"),
    ('eha_sim:\n  ros__parameters:\n\tm: 0.5\n', 'not valid YAML at line 3'),
    ('eha_sim:\n  ros__parameters:\n    m: 0.5\x01\n', 'not valid YAML: character #x0001 at'),
    ('a: 1\n---\nb: 2\n', 'not valid YAML at line 2, column 1: but found another document'),
    ('eha_sim:\n  ros_parameters:\n    m: 0.5\n', 'section eha_sim has no ros__parameters '
     'mapping (found ros_parameters; did you mean ros__parameters?)'),
    ('eha_sim:\n  ros__parameters:\n    m: 0.5\n  K1: 1.0\n', 'section eha_sim: K1 is beside '
     'ros__parameters, not inside it'),
    ('eha_sim: 5\n', 'section eha_sim must contain a ros__parameters mapping'),
    ('eha_sim:\n  ros__parameters: [1, 2]\n', 'section eha_sim: ros__parameters must be a '
     'mapping of parameter names to values, got a list'),
    ('/ns/eha_controler:\n  ros__parameters:\n    K1: 1.0\n', 'section /ns/eha_controler: '
     'eha_controler is no node of eha_joint; did you mean eha_controller?'),
    ('robot:\n  eha_sim:\n    ros__parameters:\n      m: -1.0\n', 'eha_sim.m = -1.0 is out of '
     'range'),
    ('controller_manager:\n  ros__parameters:\n    update_rate: 100\n',
     'controller_manager is no node of eha_joint (its nodes: eha_sim, eha_controller, '
     'eha_reference, eha_driver, eha_recorder)'),
    ('eha_sim:\n  ros__parameters:\n    Pss: 1.0\n', 'unknown parameter eha_sim.Pss (did you '
     'mean Ps?)'),
    ('eha_sim:\n  ros__parameters:\n    m: .nan\n', 'eha_sim.m = nan is out of range'),
    ('eha_sim:\n  ros__parameters:\n    seed: 1' + '0' * 300 + '\n', 'eha_sim.seed = 1000'),
    ('eha_sim:\n  ros__parameters:\n    use_sim_time: 1\n', 'eha_sim.use_sim_time = 1 has '
     'the wrong type: expected true or false'),
    ('/**:\n  ros__parameters:\n    pole_reel: 1.0\n', 'unknown shared parameter '
     '/**.pole_reel (did you mean pole_real?); a shared value must be a parameter of eha_sim, '
     'eha_controller, eha_reference, eha_driver'),
    ('eha_driver:\n  ros__parameters:\n    device_port: 0\n', 'eha_driver.device_port = 0 is '
     'out of range: expected integer in [1, 65535]'),
])
def test_unreadable_params_file_is_one_line_naming_it(tmp_path: Path, text: str,
                                                      expect: str) -> None:
    f = tmp_path / 'p.yaml'
    f.write_text(text, encoding='utf-8')
    with pytest.raises(P.ParamError) as err:
        P.load_params(f)
    msg = str(err.value)
    assert msg.startswith(f'{f}: ') and expect in msg and '\n' not in msg, msg
    line = refuses(sim_cli.main, 'eha sim', '--params', str(f), '--duration', '0.05')
    assert line == msg


def test_directory_and_missing_file(tmp_path: Path) -> None:
    assert params_commands(tmp_path) == [f'{tmp_path}: is a directory, not a params file'] * 3
    gone = tmp_path / 'gone.yaml'
    assert params_commands(gone) == [
        f'{gone}: cannot read params file: No such file or directory'] * 3


def test_sections_rcl_allows_are_read(tmp_path: Path) -> None:
    """Namespaced and nested section keys, wildcards, ROS's own parameters, the driver's and
    the recorder's sections, and an emptied ros__parameters are all valid."""
    f = tmp_path / 'ok.yaml'
    f.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n    rate_hz: 2000.0\n'
                 '/ns/eha_controller:\n  ros__parameters:\n    K1: 150.0\n'
                 'robot:\n  eha_reference:\n    ros__parameters:\n      amplitude: 0.01\n'
                 '/**/eha_s*:\n  ros__parameters:\n    seed: 7\n'
                 'eha_driver:\n  ros__parameters:\n    device_port: 47801\n    i_max: 0.04\n'
                 'eha_recorder:\n  ros__parameters:\n    chunk_bytes: 4096\n'
                 'eha_sim:\n  ros__parameters:\n', encoding='utf-8')
    v = P.load_params(f)
    assert v['eha_controller']['rate_hz'] == v['eha_sim']['rate_hz'] == 2000.0
    assert v['eha_controller']['K1'] == 150.0 and v['eha_reference']['amplitude'] == 0.01
    assert v['eha_sim']['seed'] == 7 and v['eha_sim']['i_max'] == 0.05  # the driver's is its own
    assert v['eha_controller']['design'] == 'discrete'  # the rest: the shipped design


def test_nodes_get_the_foreign_sections_as_warnings(tmp_path: Path) -> None:
    """The nodes' reading (``foreign=``): sections for other nodes are listed, not fatal."""
    f = tmp_path / 'robot.yaml'
    f.write_text(EHA.replace('\neha_controller:', '\neha_controler:')
                 + 'robot_state_publisher:\n  ros__parameters:\n    publish_frequency: 50.0\n',
                 encoding='utf-8')
    foreign: list[str] = []
    values = P.load_params(f, foreign=foreign)
    assert foreign == [f'{f}: eha_controler is no node of eha_joint; did you mean '
                       'eha_controller?',
                       f'{f}: robot_state_publisher is no node of eha_joint (its nodes: '
                       'eha_sim, eha_controller, eha_reference, eha_driver, eha_recorder)']
    assert values == P.defaults()


def test_declare_schema_warns_about_foreign_sections(tmp_path: Path) -> None:
    """``eha_control.ros.parameters.declare_schema`` logs them at start-up (a stand-in node:
    no DDS; test_ros_params.py runs a real one)."""
    pytest.importorskip('rcl_interfaces')
    from eha_control.ros.parameters import declare_schema

    class Param:
        def __init__(self, value: Any) -> None:
            self.value = value

    class Logger:
        def __init__(self) -> None:
            self.warnings: list[str] = []

        def warning(self, text: str) -> None:
            self.warnings.append(text)

    class Node:
        _parameter_overrides: dict[str, Any] = {}

        def __init__(self) -> None:
            self.logger = Logger()

        def get_logger(self) -> Logger:
            return self.logger

        def declare_parameter(self, name: str, default: Any, _descriptor: Any) -> Param:
            return Param(default)

    f = tmp_path / 'typo.yaml'
    f.write_text(EHA.replace('\neha_reference:', '\neha_refrence:'), encoding='utf-8')
    node = Node()
    values = declare_schema(node, 'eha_reference', ['x', '--ros-args', '--params-file', str(f)])
    assert values == P.defaults()['eha_reference']
    assert node.logger.warnings == [f'{f}: eha_refrence is no node of eha_joint; did you mean '
                                    'eha_reference? (ROS ignores that section)']


def test_set_for_a_node_the_command_does_not_configure() -> None:
    line = refuses(sim_cli.main, 'eha sim', '--set', 'eha_driver.i_max=0.1', '--duration',
                   '0.05')
    assert line == ('--set eha_driver.i_max=0.1: eha_driver is no node this command '
                    'configures; expected one of eha_sim, eha_controller, eha_reference')
    line = refuses(sim_cli.main, 'eha sim', '--set', 'eha_controler.K1=1.0')
    assert line.endswith('(did you mean eha_controller?)'), line


@pytest.mark.parametrize(('main', 'argv', 'expect'), [
    (sim_cli.main, ['--duration', 'nan'], '--duration must be > 0 s and finite, got nan'),
    (sim_cli.main, ['--duration', 'inf'], '--duration must be > 0 s and finite, got inf'),
    (check_cli.main, [str(CONFIG / 'eha.yaml'), '--spread', 'nan'],
     '--spread must be in [0, 1), got nan'),
    (check_cli.main, [str(CONFIG / 'eha.yaml'), '--points', '0'], '--points must be >= 1'),
])
def test_non_finite_options_are_usage_errors(main: Any, argv: list[str], expect: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """They were a ValueError / OverflowError / LinAlgError traceback (exit 1)."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert expect in err and 'Traceback' not in err, err
