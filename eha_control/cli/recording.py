"""The recorder's part of ``eha run`` (``eha_control.cli.run``): options, process, report.

Kept here so bring-up needs only three small, delimited calls:

* ``add_arguments(ap)`` — ``--bag DIR`` (default: a fresh ``runs/bags/eha_<UTC time>``) and
  ``--no-record``;
* ``bag_dir(opts)`` — the folder to record to (None with ``--no-record``); refuses an
  existing folder (rosbags never overwrites);
* ``recorder_args(bag, params_file, ..., loop_priority)`` — the ``eha_recorder`` node's ROS
  arguments (system-time log times even in lockstep, so the bag's receive times are real
  latencies; SCHED_FIFO below the loop nodes' when they take one);
* ``finish(bag, params_file, err)`` — after the nodes stopped: repair the bag if the
  recorder did not close it, write ``eha report``'s ``metrics.json`` and ``figure.png`` into
  ``BAG/report`` and print where everything is.  Never raises: a failed report is a warning.

Pure Python (no rclpy); the report imports lazily.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

__all__ = ['RECORDER_EXECUTABLE', 'RECORDER_MODULE', 'RECORDER_NODE', 'add_arguments',
           'bag_dir', 'finish', 'recorder_args']

RECORDER_NODE = 'eha_recorder'
RECORDER_EXECUTABLE = 'eha_recorder_node'
RECORDER_MODULE = 'eha_control.ros.recorder_node'


def add_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group('recording (eha_recorder)')
    g.add_argument('--bag', metavar='DIR', default=None,
                   help='record every contract topic to this new bag folder (MCAP); default '
                   'a fresh runs/bags/eha_<UTC time>; the report goes to DIR/report')
    g.add_argument('--no-record', action='store_true', help='do not start the recorder')


def bag_dir(opts: argparse.Namespace) -> Path | None:
    """The bag folder to create, or None; ``ValueError`` if ``--bag`` exists already."""
    if getattr(opts, 'no_record', False):
        return None
    if getattr(opts, 'bag', None):
        path = Path(opts.bag)
        if path.exists():
            msg = f'--bag {path}: exists already (a bag is never overwritten); pick a new folder'
            raise ValueError(msg)
        return path
    from datetime import datetime, timezone

    stamp = datetime.now(timezone.utc).strftime('%Y%m%d_%H%M%S')
    base = Path('runs') / 'bags' / f'eha_{stamp}'
    path, i = base, 1
    while path.exists():
        path = base.with_name(f'{base.name}_{i}')
        i += 1
    return path


def recorder_args(bag: Path, params_file: Path | None,
                  overrides: Sequence[str] = (), expect_samples: int = 0,
                  loop_priority: int = 0) -> list[str]:
    """ROS arguments for the recorder process (after ``--params-file FILE``); ``overrides``
    (``NODE.PARAM=VALUE``, as ``eha run --set`` takes them) go into the bag with the file.
    ``loop_priority``: the loop nodes' SCHED_FIFO priority; the recorder then runs under
    SCHED_FIFO too, ``RECORDER_PRIORITY_BELOW`` below it (``node_local.recorder_priority``):
    a normal process beside real-time nodes that keep the machine busy is starved and its
    bag loses samples."""
    from eha_control.params.node_local import recorder_priority

    args = ['-p', f'{RECORDER_NODE}:output_dir:={bag.resolve()}',
            '-p', f'{RECORDER_NODE}:use_sim_time:=false']
    if recorder_priority(loop_priority):
        args += ['-p', f'{RECORDER_NODE}:realtime_priority:={recorder_priority(loop_priority)}']
    if params_file is not None:
        args += ['-p', f'{RECORDER_NODE}:params_file:={Path(params_file).resolve()}']
    if expect_samples:
        args += ['-p', f'{RECORDER_NODE}:expect_samples:={int(expect_samples)}']
    if overrides:
        if any(';' in o for o in overrides):
            msg = f"an override with ';' cannot be stored in the bag: {list(overrides)}"
            raise ValueError(msg)
        args += ['-p', f"{RECORDER_NODE}:overrides:={';'.join(overrides)}"]
    return args


def finish(bag: Path, params_file: Path | None, err: IO[str]) -> dict[str, Any]:
    """Repair if needed, write the report, print the paths; the keys to add to the result."""
    out: dict[str, Any] = {'bag': str(bag), 'report_json': None, 'report_png': None}
    if not bag.is_dir():
        print(f'eha run: no bag was written ({bag} does not exist)', file=err)
        return out
    try:
        from eha_control.bag import repair

        if not (bag / 'metadata.yaml').is_file():
            res = repair(bag)
            print(f"eha run: the recorder did not close {bag}; repaired it "
                  f"({res.get('messages')} messages kept)", file=err)
        from eha_control.analysis.report import write_report

        m = write_report(bag, bag / 'report',
                         params_file=str(params_file) if params_file else None)
        out['report_json'] = m.get('metrics_json')
        out['report_png'] = m.get('plot')
        print(f'eha run: bag     {bag}', file=err)
        print(f"eha run: report  {m.get('metrics_json')}", file=err)
        if m.get('plot'):
            print(f"eha run: figure  {m['plot']}", file=err)
        else:
            print(f"eha run: figure skipped: {m.get('plot_skipped')}", file=err)
    except Exception as exc:  # noqa: BLE001 - the run's result must not depend on the report
        print(f'eha run: bag {bag} written, but the report failed: {exc}', file=err)
    return out
