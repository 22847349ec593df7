"""``colcon build`` produces the install tree that ``ros2 run eha_joint <exe>`` needs.

colcon runs from its own venv (``.venv-colcon``, made by ``make colcon-venv``, which ``make test``
runs first) so that it never touches ``.venv``.  If colcon cannot be installed, these tests are
skipped and the skip says why; ``EHA_COLCON=/path/to/colcon`` uses another colcon.

The package sources are copied into a temporary workspace so the build never writes into the
working tree.  Two builds: a plain one (``setup.py install``, the ``[install]`` section of
``setup.cfg``) and ``--symlink-install`` (``setup.py develop``, the ``[develop]`` section).
The last test checks the other way in: ``pip install -e .`` puts the scripts in the venv's bin/.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PKG = 'eha_joint'
PY_DIR = f'python{sys.version_info.major}.{sys.version_info.minor}'
#: What the package must ship as ``lib/eha_joint/<exe>`` (setup.py may add more).
EXES = (
    'eha',
    'eha_sim_node',
    'eha_controller_node',
    'eha_reference_node',
    'eha_recorder_node',
    'eha_driver_node',
    'eha_emulator',
    'eha_composed',
)
#: What a colcon workspace needs of the source tree.
SOURCES = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'config', 'launch',
           'eha_control', 'eha_sim', 'eha_msgs_py')
BUILD_TIMEOUT_S = 180

#: two colcon builds of the package (5-10 s each on the 2-core VM)
pytestmark = pytest.mark.slow


def _find_colcon() -> tuple[Path | None, str]:
    """The colcon executable, installing it with ``make colcon-venv`` if needed."""
    given = os.environ.get('EHA_COLCON')
    if given:
        path = Path(given)
        return (path, '') if path.is_file() else (None, f'EHA_COLCON={given} does not exist')
    path = REPO / '.venv-colcon' / 'bin' / 'colcon'
    if path.is_file():
        return path, ''
    make = shutil.which('make')
    if make is None:
        return None, 'no .venv-colcon/bin/colcon and no `make` to create it (make colcon-venv)'
    proc = subprocess.run([make, '-s', '-C', str(REPO), 'colcon-venv'], capture_output=True,
                          text=True, timeout=600, check=False)
    if path.is_file():
        return path, ''
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-5:]
    return None, 'colcon could not be installed by `make colcon-venv`: ' + ' | '.join(tail)


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH',
                        'CMAKE_PREFIX_PATH', 'VIRTUAL_ENV', 'PYTHONHOME')}
    env.update(extra)
    return env


def _build(colcon: Path, ws: Path, *extra: str) -> Path:
    """Copy the package into ``ws/src`` and colcon-build it; return the package's prefix."""
    src = ws / 'src' / PKG
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        origin = REPO / name
        if origin.is_dir():
            shutil.copytree(origin, src / name, ignore=ignore)
        else:
            shutil.copy2(origin, src / name)
    cmd = [str(colcon), '--log-base', str(ws / 'log'), 'build',
           '--base-paths', str(ws / 'src'),
           '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
           '--event-handlers', 'console_direct-', *extra]
    env = _clean_env(COLCON_HOME=str(ws / 'colcon_home'), PYTHONDONTWRITEBYTECODE='1')
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True,
                          timeout=BUILD_TIMEOUT_S, check=False)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    assert f'Finished <<< {PKG}' in proc.stdout, proc.stdout
    return ws / 'install' / PKG


@pytest.fixture(scope='module')
def colcon() -> Path:
    path, why = _find_colcon()
    if path is None:
        pytest.skip(why)
    return path


@pytest.fixture(scope='module')
def prefix(colcon: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Install prefix of a plain ``colcon build``."""
    return _build(colcon, tmp_path_factory.mktemp('ws'))


def _console_scripts(prefix: Path) -> list[str]:
    """Console scripts recorded in the installed egg-info (every entry point setup.py declares)."""
    (egg_info,) = (prefix / 'lib' / PY_DIR / 'site-packages').glob(f'{PKG}-*.egg-info')
    parser = configparser.ConfigParser()
    parser.read(egg_info / 'entry_points.txt')
    return sorted(parser['console_scripts'])


def _assert_ros2_run_layout(prefix: Path, names: tuple[str, ...] | list[str]) -> None:
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    assert marker.is_file(), f'ament index entry missing: {marker}'
    assert (prefix / 'share' / PKG / 'package.xml').is_file()
    shipped = sorted(p.name for p in (REPO / 'config').glob('*.yaml'))
    assert shipped, 'config/ has no *.yaml to install'
    installed = sorted(p.name for p in (prefix / 'share' / PKG / 'config').glob('*.yaml'))
    assert installed == shipped
    # what `ros2 launch eha_joint <file>` finds (test_launch_files.py checks their contents)
    launch = sorted(p.name for p in (REPO / 'launch').glob('*.launch.xml'))
    assert launch, 'launch/ has no *.launch.xml to install'
    assert sorted(p.name for p in (prefix / 'share' / PKG / 'launch').glob('*.launch.xml')) == launch
    lib = prefix / 'lib' / PKG
    for name in names:
        exe = lib / name
        assert exe.is_file(), f'{exe} missing (ros2 run {PKG} {name} would fail)'
        assert os.access(exe, os.X_OK), f'{exe} is not executable'
    assert not (prefix / 'bin').exists(), 'console scripts went to bin/, not lib/eha_joint/'


def test_install_tree_has_what_ros2_run_needs(prefix: Path) -> None:
    scripts = _console_scripts(prefix)
    assert set(EXES) <= set(scripts), f'setup.py lacks {set(EXES) - set(scripts)}'
    _assert_ros2_run_layout(prefix, scripts)


def test_ament_index_resolves_the_executables(prefix: Path) -> None:
    """What ``ros2 run`` does: the ament index names the prefix, the exe is in lib/<pkg>/."""
    code = ('import sys; from ament_index_python.packages import get_package_prefix; '
            f'print(get_package_prefix({PKG!r}))')
    env = _clean_env(AMENT_PREFIX_PATH=str(prefix))
    proc = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert Path(proc.stdout.strip()) == prefix


def test_installed_eha_starts(prefix: Path, tmp_path: Path) -> None:
    """``lib/eha_joint/eha --help`` runs from the install alone (only PYTHONPATH set)."""
    exe = prefix / 'lib' / PKG / 'eha'
    env = _clean_env(PYTHONPATH=str(prefix / 'lib' / PY_DIR / 'site-packages'))
    proc = subprocess.run([str(exe), '--help'], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith('usage: eha'), proc.stdout


def test_installed_package_finds_its_config_in_share(prefix: Path, tmp_path: Path) -> None:
    """Away from the source tree, ``config_path`` falls back to ``share/eha_joint/config``."""
    name = sorted(p.name for p in (REPO / 'config').glob('*.yaml'))[0]
    code = ('import eha_control, eha_control.params as p; '
            f'print(eha_control.__file__); print(p.config_path({name!r}))')
    env = _clean_env(PYTHONPATH=str(prefix / 'lib' / PY_DIR / 'site-packages'),
                     AMENT_PREFIX_PATH=str(prefix))
    proc = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    module_file, config = proc.stdout.split()
    assert Path(module_file).is_relative_to(prefix), f'imported the source tree: {module_file}'
    assert Path(config) == prefix / 'share' / PKG / 'config' / name


def test_symlink_install_puts_executables_in_lib(colcon: Path, tmp_path: Path) -> None:
    """``colcon build --symlink-install`` (setup.py develop) honours setup.cfg's [develop]."""
    prefix = _build(colcon, tmp_path, '--symlink-install')
    _assert_ros2_run_layout(prefix, EXES)


def test_pip_install_puts_executables_in_the_venv_bin() -> None:
    """The other way in: ``pip install -e .`` (``make venv``) ignores setup.cfg's lib/ dirs."""
    import importlib.metadata
    import sysconfig

    try:
        dist = importlib.metadata.distribution(PKG)
    except importlib.metadata.PackageNotFoundError:
        pytest.skip(f'{PKG} is not pip-installed in {sys.prefix} (run `make venv`)')
    scripts = {ep.name for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert set(EXES) <= scripts
    bin_dir = Path(sysconfig.get_path('scripts'))
    for name in EXES:
        assert (bin_dir / name).is_file(), f'{bin_dir / name} missing'
    assert not (Path(sys.prefix) / 'lib' / PKG).exists()
