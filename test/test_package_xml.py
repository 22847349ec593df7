"""package.xml declares every ROS package the code imports, and nothing it does not.

The imports are read from the source (``ast``, ``test/import_graph.py``), inside functions
too: a ROS package imported only where it is used (``rcl_interfaces`` in the parameter
helpers, ``ament_index_python`` for an installed ``config/``) is still a dependency of an
install.  What the package itself imports is an ``exec_depend`` (or ``depend``); what only
the tests import may be a ``test_depend``.  The Python libraries that rosdep knows (NumPy,
PyYAML, pytest) are checked by their rosdep keys.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import import_graph as ig

REPO = ig.REPO

#: import name -> rosdep key, for the non-ROS libraries package.xml declares
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml', 'pytest': 'python3-pytest'}
#: non-ROS imports that come from pip (setup.py's extras), not from package.xml, and why
PIP_ONLY = {
    'rosbags': 'bag reading and writing (extras "bag"); not in rosdep',
    'mcap': 'the MCAP reader the tests check bags with (extras "bag")',
    'matplotlib': 'figures, optional (extras "plot"): without it the report skips its plot',
    'lz4': 'reading an lz4-compressed bag chunk, optional',
    'backports': 'backports.zstd: reading a zstd-compressed chunk before Python 3.14, optional',
    'compression': 'compression.zstd: the standard library from Python 3.14',
}


def depends() -> dict[str, set[str]]:
    root = ET.parse(REPO / 'package.xml').getroot()
    out: dict[str, set[str]] = {}
    for tag in ('depend', 'exec_depend', 'build_depend', 'build_export_depend',
                'test_depend'):
        out[tag] = {(e.text or '').strip() for e in root.findall(tag)}
    return out


def _test_files() -> list:
    return sorted((REPO / 'test').glob('*.py'))


def _local_test_modules() -> set[str]:
    return {p.stem for p in _test_files()}


def test_every_ros_import_of_the_package_is_an_exec_depend() -> None:
    d = depends()
    run = d['depend'] | d['exec_depend']
    used = {top for top in ig.external_imports() if ig.is_ros(top)}
    missing = {top: [f'{p.relative_to(REPO)}:{line}' for p, line, _ in
                     ig.external_imports()[top]] for top in sorted(used - run)}
    assert not missing, f'package.xml lacks <exec_depend> for {missing}'


def test_every_ros_import_of_the_tests_is_declared() -> None:
    d = depends()
    declared = d['depend'] | d['exec_depend'] | d['test_depend']
    ext = ig.external_imports(files=_test_files())
    used = {top for top in ext if ig.is_ros(top)}
    assert not used - declared, f'package.xml lacks <test_depend> for {sorted(used - declared)}'


def test_every_declared_ros_package_is_imported() -> None:
    d = depends()
    declared = {n for n in d['depend'] | d['exec_depend'] | d['test_depend']
                if n not in ROSDEP_KEYS.values()}
    used = {top for top in ig.external_imports() if ig.is_ros(top)}
    used |= {top for top in ig.external_imports(files=_test_files()) if ig.is_ros(top)}
    assert not declared - used, f'declared but never imported: {sorted(declared - used)}'


def test_the_other_libraries_are_rosdep_keys_or_pip_extras() -> None:
    d = depends()
    run = d['depend'] | d['exec_depend']
    local = _local_test_modules()
    for top, where in ig.external_imports().items():
        if ig.is_ros(top):
            continue
        if top in ROSDEP_KEYS:
            assert ROSDEP_KEYS[top] in run, (top, ROSDEP_KEYS[top])
        else:
            assert top in PIP_ONLY, (f'{top} ({where[0][0].relative_to(REPO)}:{where[0][1]}) '
                                     'is neither a rosdep key of package.xml nor a known pip '
                                     'extra')
    for top in ig.external_imports(files=_test_files()):
        if ig.is_ros(top) or top in local:
            continue
        if top in ROSDEP_KEYS:
            assert ROSDEP_KEYS[top] in run | d['test_depend'], (top, ROSDEP_KEYS[top])
        else:
            assert top in PIP_ONLY, top


def test_is_ros_classifies_the_names() -> None:
    for name in ('rclpy', 'sensor_msgs', 'std_srvs', 'rcl_interfaces', 'builtin_interfaces',
                 'ament_index_python', 'rosgraph_msgs'):
        assert ig.is_ros(name), name
    for name in ('numpy', 'yaml', 'rosbags', 'mcap', 'eha_msgs_py', 'matplotlib'):
        assert not ig.is_ros(name), name
