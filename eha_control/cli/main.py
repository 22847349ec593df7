"""``eha`` — the command-line front end.  Each subcommand lives in its own module that exposes
``main(argv: list[str]) -> int``; this file only dispatches (imports are lazy, so ``eha sim``
never loads rclpy).

Exit codes: 0 success, 1 the command ran and found a failure (unstable, node died, ...),
2 bad usage or bad parameters (the message names the parameter, its file and its range).
"""

from __future__ import annotations

import importlib
import os
import sys

__all__ = ['COMMANDS', 'main']

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    'sim': ('eha_control.cli.sim', 'offline closed loop (no ROS): metrics, figure'),
    'check': ('eha_control.cli.check', 'spectral radius of the sampled closed loop (ZOH + delay)'),
    'run': ('eha_control.cli.run', 'start sim, controller, reference (and recorder) nodes'),
    'report': ('eha_control.cli.report', 'metrics JSON and the paper figure from a bag'),
    'bag': ('eha_control.cli.bag', 'bag utilities (repair after a crash, info)'),
    'compare': ('eha_control.cli.compare', 'controllers side by side on the same plant and noise'),
    'robust': ('eha_control.cli.robust', 'vectorised Monte-Carlo over plant parameters'),
    'bench': ('eha_control.cli.bench', 'measure the loop against its limits'),
}


#: environment a subcommand needs before its imports: ``eha run`` forks its nodes from its own
#: warm interpreter, which must have no thread then (an OpenBLAS pool is started when numpy
#: is imported; eha_control.cli.launcher)
ENV: dict[str, dict[str, str]] = {'run': {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'}}


def _usage() -> str:
    lines = ['usage: eha <command> [options]   (eha <command> --help for its options)', '']
    lines += [f'  {name:<8} {text}' for name, (_, text) in COMMANDS.items()]
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ('-h', '--help', 'help'):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    entry = COMMANDS.get(name)
    if entry is None:
        print(f'eha: unknown command {name!r}\n\n{_usage()}', file=sys.stderr)
        return 2
    for key, value in ENV.get(name, {}).items():
        os.environ.setdefault(key, value)
    module = importlib.import_module(entry[0])
    return int(module.main(rest) or 0)


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
