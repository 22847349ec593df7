"""A stand-in node for the launcher tests (test/test_launcher.py): ``main()`` does what its
command line says (``ProcessSpec(ros=False)``: ``--params FILE ACTION [ARG]``).

* ``report N``: print what the process looks like (argv, session, parent-death signal,
  signal handlers and mask, open fds, threads) as one JSON line on stdout, a line on
  stderr, return N;
* ``raise``: an uncaught exception;  ``sysexit TEXT``: ``sys.exit(TEXT)``;
* ``sleep``: print ``sleeping`` and sleep (until a signal ends it; SIGINT: the default
  KeyboardInterrupt, uncaught).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import threading
import time


def _handler_name(sig: int) -> str:
    h = signal.getsignal(sig)
    if h is signal.default_int_handler:
        return 'default_int_handler'
    if h in (signal.SIG_DFL, signal.SIG_IGN):
        return signal.Handlers(h).name
    return repr(h)


def _pdeathsig() -> int:
    libc = ctypes.CDLL(None, use_errno=True)
    out = ctypes.c_int(0)
    libc.prctl(2, ctypes.byref(out))  # PR_GET_PDEATHSIG
    return out.value


def main() -> int | None:
    action = sys.argv[3]
    if action == 'report':
        info = {
            'argv': sys.argv, 'pid': os.getpid(), 'sid': os.getsid(0), 'pgid': os.getpgid(0),
            'pdeathsig': _pdeathsig(),
            'handlers': {s.name: _handler_name(s) for s in (signal.SIGINT, signal.SIGTERM,
                                                             signal.SIGHUP, signal.SIGPIPE)},
            'blocked': sorted(int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])),
            'fds': sorted(int(f) for f in os.listdir('/proc/self/fd')),
            'python_threads': threading.active_count(),
            'rclpy_imported': 'rclpy' in sys.modules,
        }
        print(json.dumps(info))
        print('to stderr', file=sys.stderr)
        return int(sys.argv[4])
    if action == 'raise':
        msg = 'launcher_child failed on purpose'
        raise RuntimeError(msg)
    if action == 'sysexit':
        sys.exit(sys.argv[4])
    if action == 'sleep':
        print('sleeping', flush=True)
        while True:
            time.sleep(0.05)
    return 99


if __name__ == '__main__':
    sys.exit(main())
