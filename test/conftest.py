"""Shared fixtures and the rules of the test tiers (markers are registered in pytest.ini).

Tiers:

* ``ros``      the test starts rclpy (an in-test node or node processes) and talks over DDS;
* ``realtime`` its verdict depends on wall-clock timing (1 kHz loops, stall and latency bounds);
* ``slow``     it takes more than a few seconds on the 2-core VM (see pytest.ini).

``make test-unit`` runs ``-m "not ros and not slow and not realtime"`` on both cores (the pure
tier, no DDS); ``make test`` runs everything (the untimed tests on both cores, each ROS one in a
domain of its own, then the ``realtime`` ones one at a time), with ``EHA_REQUIRE_ROS=1``: there
a test skipped because an import failed (``pytest.importorskip('rclpy')``, ``'rosbags'``, ...)
is a failure, not a skip, so a broken install cannot turn the ROS suite into skips and a green
run.  With ``EHA_RERUN_ROS=1`` (``make test``) a ``ros`` or ``realtime`` test that fails runs
again, up to twice, 5 s apart (pytest-rerunfailures; colcon test's ``--retest-until-pass 2``):
on a shared 2-core machine one run in several loses a 1 kHz deadline to another tenant, and a
busy neighbour can slow the whole VM for a minute.  The summary line counts the re-runs and
prints each one's failure, and a pure test is never re-run.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # the helper modules (ros_util, safety_util, ...) sit here
    sys.path.insert(0, str(HERE))

#: set by ``make test``: a skip for a missing import fails the run
REQUIRE_ENV = 'EHA_REQUIRE_ROS'
#: set by ``make test``: a failed ``ros``/``realtime`` test runs again, up to twice
RERUN_ENV = 'EHA_RERUN_ROS'
RERUN_MARKERS = ('ros', 'realtime')


def _require() -> bool:
    return os.environ.get(REQUIRE_ENV, '') not in ('', '0')


def _import_skip_reason(rep: Any) -> str | None:
    """The reason of a skip raised by ``pytest.importorskip``, else None."""
    if not rep.skipped:
        return None
    lr = rep.longrepr
    reason = lr[2] if isinstance(lr, tuple) and len(lr) == 3 else str(lr)
    return reason if 'could not import' in reason else None


def _fail_import_skip(rep: Any) -> None:
    reason = _import_skip_reason(rep)
    if reason is None or not _require():
        return
    rep.outcome = 'failed'
    rep.longrepr = (f'{REQUIRE_ENV}=1 (make test): this skip is a failure: {reason}\n'
                    'make test installs every dependency (make venv); a missing import '
                    'means a broken install, not a test that does not apply')


def pytest_collection_modifyitems(config: Any, items: list[Any]) -> None:
    """Under EHA_RERUN_ROS=1: ``flaky(reruns=2)`` on each ``ros``/``realtime`` test."""
    if os.environ.get(RERUN_ENV, '') in ('', '0'):
        return
    if not config.pluginmanager.hasplugin('rerunfailures'):
        msg = f'{RERUN_ENV}=1 needs pytest-rerunfailures (make venv installs it)'
        raise pytest.UsageError(msg)
    delay = float(os.environ.get('EHA_RERUN_DELAY', '5'))  #: [s] (test_tiers sets 0)
    for item in items:
        if any(item.get_closest_marker(m) for m in RERUN_MARKERS):
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=delay))


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """Under EHA_RERUN_ROS=1: why each re-run test failed before it was run again (the end
    of each report), so a pass on a later run still shows what went wrong."""
    reruns = terminalreporter.stats.get('rerun', [])
    if not reruns:
        return
    terminalreporter.section(f'{len(reruns)} re-run: the failure before each')
    for rep in reruns:
        text = getattr(rep, 'longreprtext', '') or str(rep.longrepr)
        terminalreporter.line(f'{rep.nodeid}:')
        terminalreporter.line('\n'.join(text.splitlines()[-40:]))


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: Any) -> Iterator[None]:
    """Module-level ``importorskip`` (the ROS and bag suites) under EHA_REQUIRE_ROS=1."""
    outcome = yield
    _fail_import_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: Any, call: Any) -> Iterator[None]:
    """``importorskip`` inside a test or a fixture under EHA_REQUIRE_ROS=1."""
    outcome = yield
    _fail_import_skip(outcome.get_result())


# -- ROS domains -------------------------------------------------------------------------

@pytest.fixture
def domain() -> Iterable[int]:
    """A private ROS_DOMAIN_ID in 10-29 for one test: no DDS port of it bound on this host,
    and claimed with a lock file, so two test runs at once (another engineer running these
    tests too) never share a domain (``test/domains.py``)."""
    from domains import claim, release

    d, lock = claim(range(10, 30), os.getpid() % 20)
    try:
        yield d
    finally:
        release(lock)


# -- processes ---------------------------------------------------------------------------

@pytest.fixture
def procs() -> Iterable[Any]:
    """``recording_helpers.Procs``: every process a test starts through it is ended after it."""
    from recording_helpers import Procs

    p = Procs()
    yield p
    p.close()


# -- offline runs and the bags made from them ----------------------------------------------

@pytest.fixture(scope='session')
def offline_run() -> Any:
    """``offline.simulate(config/eha.yaml, 0.6 s)`` at one sample per message and a deadline
    of 1 (the file's design, the loop timing of M = 1): the run the report tests and the
    no-rclpy check write as bags."""
    from eha_control.analysis.offline import simulate
    from eha_control.params import config_path, load_params

    p = load_params(config_path('eha.yaml'))
    p['eha_sim'].update(samples_per_message=1, command_delay=1)
    p['eha_controller']['delay_comp'] = 1
    return simulate(p, duration=0.6, delay=1)


@pytest.fixture(scope='session')
def lockstep_bag(tmp_path_factory: pytest.TempPathFactory, offline_run: Any) -> Path:
    """``offline_run`` written as a lockstep bag (with its params file), once per session."""
    from eha_control.params import config_path
    from run_bags import write_run_bag

    return write_run_bag(tmp_path_factory.mktemp('bags') / 'lockstep', offline_run,
                         params_file=config_path('eha.yaml'))


# A process started in the background by a non-interactive shell (`cmd &`, nohup) inherits
# SIGINT ignored, and Python then installs no KeyboardInterrupt handler; every process a test
# starts would inherit that too, and `eha run` would not stop on the SIGINT the shutdown
# tests send (test_interrupted_bringup_stops_its_nodes failed three times in a row in two
# fresh-clone CI runs started with `nohup ... &`).  The suite behaves the same whichever way
# it is started: Python's handler here, which exec resets to the default in each child.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # (not the main thread: nothing to restore from here)
        pass
