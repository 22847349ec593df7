"""``eha run``'s process starter: a *warm fork* launcher, with ``exec`` as the fallback.

Every node of a bring-up pays the same start-up before it can create its DDS participant:
the interpreter, ``import rclpy`` and numpy, the node modules, the type support of every
message and service type it uses (rclpy's ``create_node`` alone imports ``rcl_interfaces``,
``service_msgs``, numpy and ``rosidl_generator_py`` for its parameter services: ~0.3 s of
its ~0.32 s).  With 4-5 processes starting at once on a 2-core machine that is ~1.1 s of CPU
each, paid in parallel on too few cores (docs/performance.md, "Start-up").

``Launcher.warm_up`` pays it once, in ``eha run``'s own process, before that process has a
DDS participant or any thread of its own (the monitor is created after the launch); then
``Launcher.start`` forks each node process from the warm interpreter.  The child:

* starts a new session (``os.setsid``) and dies with ``eha run`` (``PR_SET_PDEATHSIG``:
  SIGTERM), as ``subprocess.Popen(start_new_session=True, preexec_fn=die_with_parent)``;
* closes every inherited file descriptor but 0-2, writes stdout/stderr to its log file;
* gets the signal handlers and mask of a fresh interpreter (the node installs its own);
* gets ``sys.argv`` as the console script would (``ProcessSpec.arguments``), calls the
  module's ``main()`` and ``os._exit``\\ s with its exit code, converted as ``sys.exit``
  does; an uncaught exception prints its traceback to the log and gives 1, an uncaught
  ``KeyboardInterrupt`` ends the process by SIGINT, as ``python -m`` does.

Each node is still a process of its own with its own rclpy context and DDS participant:
only the imported modules are shared (copy-on-write).  The parent keeps a ``ForkedProcess``
(the part of ``subprocess.Popen`` that ``eha run`` uses: ``pid``, ``args``, ``returncode``,
``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``).

Fork needs a parent without threads: a thread holding a lock at the fork leaves it held
forever in the child.  ``import rclpy`` loads LTTng-UST (ROS 2 tracing), whose constructor
starts two listener threads; LTTng-UST's own fork hooks (``ust_before_fork`` ...: what its
``liblttng-ust-fork.so`` preload calls) quiesce them around the fork and restart them in the
child.  Any other thread (a Python thread, an OpenBLAS pool: ``eha`` sets
``OPENBLAS_NUM_THREADS=1`` for ``eha run`` before numpy is imported) makes the launcher
use ``exec`` instead, and says why.  ``EHA_RUN_EXEC=1`` (or ``Launcher(fork=False)``) asks
for ``exec`` always: the ``ProcessSpec.command()`` that ``ros2 run`` would run.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

__all__ = ['EXEC_ENV', 'ForkedProcess', 'Launcher', 'fork_blocker', 'tasks', 'warm_type_support']

#: set to 1: start every process with exec (``subprocess.Popen``), never fork
EXEC_ENV = 'EHA_RUN_EXEC'

#: threads that library constructors started during ``warm_up`` (LTTng-UST's listeners);
#: None: not measured in this process (rclpy was imported before the warm-up)
_native_threads: int | None = None


def tasks() -> int:
    """Threads of this process (from /proc; 1 where /proc is missing)."""
    try:
        return len(os.listdir('/proc/self/task'))
    except OSError:
        return 1


def _ust_libs() -> list[Any]:
    """The LTTng-UST libraries mapped in this process, each with its fork hooks (ctypes)."""
    paths: list[str] = []
    try:
        with open('/proc/self/maps', encoding='utf-8') as f:
            for line in f:
                p = line.rsplit(None, 1)[-1]
                name = os.path.basename(p)
                if (name.startswith('liblttng-ust') and '.so' in name and 'tracepoint' not in name
                        and p not in paths and p.startswith('/')):
                    paths.append(p)
    except OSError:
        return []
    libs = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for prefix in ('lttng_ust_', 'ust_'):  # 2.13 names, 2.12 names
            try:
                hooks = tuple(getattr(lib, f'{prefix}{n}') for n in (
                    'before_fork', 'after_fork_parent', 'after_fork_child'))
            except AttributeError:
                continue
            libs.append(hooks)
            break
        else:
            libs.append(None)  # mapped without hooks: fork is unsafe
    return libs


def fork_blocker(ust: Sequence[Any] | None = None) -> str | None:
    """Why this process must not fork now (None: it may).  ``ust``: ``_ust_libs()``."""
    if sys.platform != 'linux' or not hasattr(os, 'fork'):
        return f'no fork on {sys.platform}'
    if threading.active_count() != 1:
        return f'{threading.active_count()} Python threads are running'
    ust = _ust_libs() if ust is None else ust
    if any(h is None for h in ust):
        return 'LTTng-UST is loaded without its fork hooks'
    if ust and _native_threads is None:
        return 'rclpy was imported before the warm-up: its threads cannot be told apart'
    native = _native_threads if ust else 0
    n = tasks()
    if n > 1 + (native or 0):
        return f'{n} threads are running' + (f' ({1 + native} expected)' if native else '')
    return None


def warm_type_support() -> int:
    """Load the type support of every ROS message and service class imported so far (what
    rclpy's ``check_for_type_support`` would load in each node); how many were loaded."""
    n = 0
    for mod in list(sys.modules.values()):
        name = getattr(mod, '__name__', '')
        if '.msg._' not in name and '.srv._' not in name:
            continue
        for obj in list(vars(mod).values()):
            meta = type(obj)
            if (isinstance(obj, type) and getattr(obj, '__module__', None) == name
                    and hasattr(meta, '__import_type_support__')
                    and getattr(meta, '_TYPE_SUPPORT', 0) is None):
                try:
                    meta.__import_type_support__()
                    n += 1
                except Exception:  # noqa: BLE001, S112 - the node will load (and report) it
                    continue
    return n


def warm_log_caches() -> None:
    """Fill what rclpy's logger reads at every call: each ``get_logger().info(...)`` finds
    its caller with ``inspect.getframeinfo``, whose first call maps every imported module to
    its file (~0.05 s with rclpy, numpy and the nodes imported) and reads the caller's source
    (``linecache``).  Done here once, the forked nodes inherit both caches."""
    import inspect
    import linecache

    try:
        from rclpy.impl.rcutils_logger import CallerId

        CallerId()  # (also registers rclpy's own files, which it skips)
        inspect.getframeinfo(sys._getframe())  # noqa: SLF001
    except Exception:  # noqa: BLE001, S110 - a cache only
        pass
    for mod in list(sys.modules.values()):
        f = getattr(mod, '__file__', None) or ''
        if f.endswith('.py') and any(p in f for p in ('/eha_control/', '/eha_sim/', '/rclpy/')):
            linecache.getlines(f)


#: imported before the node modules: what every rclpy node process builds (its parameter,
#: type-description and logger services, its time source, the EventsExecutor)
_RCLPY_MODULES = ('rclpy', 'rclpy.node', 'rclpy.executors', 'rclpy.experimental',
                  'rclpy.signals', 'rclpy.duration', 'rclpy.parameter_service',
                  'rclpy.time_source', 'rclpy.type_description_service',
                  'rclpy.logging_service', 'rosgraph_msgs.msg', 'diagnostic_msgs.msg')


class ForkedProcess:
    """A forked child, seen through the part of ``subprocess.Popen`` that ``eha run`` and its
    tests use."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def __repr__(self) -> str:
        return f'<ForkedProcess pid {self.pid} returncode {self.returncode} {self.args[:1]}>'

    def _reap(self, flags: int) -> int | None:
        if self.returncode is not None:
            return self.returncode
        try:
            pid, status = os.waitpid(self.pid, flags)
        except ChildProcessError:  # reaped by someone else: the code is lost
            self.returncode = 255
            return self.returncode
        if pid == self.pid:
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def poll(self) -> int | None:
        """The exit code (negative: the signal that ended it), or None while it runs."""
        return self._reap(os.WNOHANG)

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the exit; ``subprocess.TimeoutExpired`` after ``timeout`` seconds."""
        if timeout is None:
            code = self._reap(0)
            assert code is not None
            return code
        end = time.monotonic() + timeout
        delay = 0.0005
        while (code := self.poll()) is None:
            left = end - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(min(delay, left))
            delay = min(delay * 2, 0.05)
        return code

    def send_signal(self, sig: int) -> None:
        """Signal it, unless it has been reaped (its pid may be someone else's by then)."""
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Launcher:
    """Starts the processes of a bring-up: forked from this warm interpreter when it can,
    else with exec (``subprocess.Popen`` of ``ProcessSpec.command``)."""

    def __init__(self, params_file: Path, *, fork: bool = True) -> None:
        self.params_file = params_file
        self.fork = fork and os.environ.get(EXEC_ENV, '') in ('', '0')
        #: why the launcher uses exec although fork was asked for (None: it forks, or exec
        #: was asked for)
        self.fallback: str | None = None
        self._mains: dict[str, Any] = {}
        self._ust: list[Any] = []
        self.warm_s = 0.0

    @property
    def mode(self) -> str:
        return 'fork' if self.fork and self.fallback is None else 'exec'

    def warm_up(self, modules: Iterable[str]) -> None:
        """Import rclpy, the node ``modules`` and their type support here, once (fork mode);
        a module that fails to import is left to its own process (exec), whose log says why."""
        global _native_threads  # noqa: PLW0603 - measured once per process
        if not self.fork:
            return
        t0 = time.monotonic()
        try:
            if 'rclpy' not in sys.modules:
                self.fallback = fork_blocker([])
                if self.fallback is not None:
                    return
                before = tasks()
                importlib.import_module('rclpy')
                if _native_threads is None:  # LTTng-UST's listeners, started by its loading
                    _native_threads = tasks() - before
            for m in _RCLPY_MODULES:
                importlib.import_module(m)
        except Exception as exc:  # noqa: BLE001 - no rclpy here: exec reports it per node
            self.fallback = f'cannot import rclpy: {exc}'
            return
        for m in modules:
            try:
                self._mains[m] = importlib.import_module(m).main
            except Exception:  # noqa: BLE001, S112
                continue
        warm_type_support()
        warm_log_caches()
        self._ust = _ust_libs()
        self.fallback = fork_blocker(self._ust)
        self.warm_s = time.monotonic() - t0

    def start(self, spec: Any, out: IO[bytes] | None) -> subprocess.Popen[bytes] | ForkedProcess:
        """Start ``spec`` (a ``bringup.ProcessSpec``) with stdout and stderr to ``out`` (None:
        this process's)."""
        from eha_control.cli.bringup import die_with_parent

        main = self._mains.get(spec.module)
        if self.mode == 'fork' and main is not None:
            reason = fork_blocker(self._ust)
            if reason is None:
                return self._fork(spec, main, out)
            self.fallback = reason
        return subprocess.Popen(
            spec.command(self.params_file), stdout=out,
            stderr=subprocess.STDOUT if out is not None else None, start_new_session=True,
            preexec_fn=die_with_parent)

    def _fork(self, spec: Any, main: Any, out: IO[bytes] | None) -> ForkedProcess:
        argv = [spec.argv0(), *spec.arguments(self.params_file)]
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except (OSError, ValueError, AttributeError):
                pass
        out_fd = out.fileno() if out is not None else None
        parent = os.getpid()
        ust = self._ust
        sigsets = [ctypes.create_string_buffer(1024) for _ in ust]
        for (before, _p, _c), ss in zip(ust, sigsets):
            before(ss)
        pid = os.fork()
        if pid == 0:  # the child: never returns
            _child(main, argv, out_fd, parent, ust, sigsets)
        for (_b, after_parent, _c), ss in reversed(list(zip(ust, sigsets))):
            after_parent(ss)
        return ForkedProcess(pid, argv)


_FRESH_HANDLERS = {signal.SIGINT: signal.default_int_handler,
                   signal.SIGPIPE: signal.SIG_IGN, signal.SIGXFSZ: signal.SIG_IGN}


def _child(main: Any, argv: list[str], out_fd: int | None, parent: int, ust: Sequence[Any],
           sigsets: Sequence[Any]) -> None:
    """The forked node process: set it up as exec would, run ``main``, exit with its code."""
    code = 1
    try:
        try:
            keep = {0, 1, 2} | ({out_fd} if out_fd is not None else set())
            for fd in _open_fds():  # as Popen(close_fds=True), before LTTng opens its own
                if fd not in keep:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            for (_b, _p, after_child), ss in reversed(list(zip(ust, sigsets))):
                after_child(ss)
            os.setsid()
            _die_with(parent)
            if out_fd is not None:
                os.dup2(out_fd, 1)
                os.dup2(out_fd, 2)
                if out_fd > 2:
                    os.close(out_fd)
            for sig in signal.valid_signals():
                if sig in (signal.SIGKILL, signal.SIGSTOP):
                    continue
                want = _FRESH_HANDLERS.get(sig, signal.SIG_DFL)
                try:
                    if signal.getsignal(sig) not in (want, None):
                        signal.signal(sig, want)
                except (OSError, ValueError):
                    pass
            signal.pthread_sigmask(signal.SIG_SETMASK, set())
            signal.set_wakeup_fd(-1)
            import atexit

            atexit._clear()  # noqa: SLF001 - the parent's exit handlers are not this process's
            sys.argv = list(argv)
            code = _exit_code(main())
        except SystemExit as exc:
            code = _exit_code(exc.code)
        except KeyboardInterrupt:
            traceback.print_exc()
            _flush()
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)  # as python -m: death by SIGINT
        except BaseException:  # noqa: BLE001 - the traceback goes to the log, as exec's would
            traceback.print_exc()
            code = 1
        try:
            import atexit

            atexit._run_exitfuncs()  # noqa: SLF001
        except BaseException:  # noqa: BLE001, S110
            pass
        _flush()
    finally:
        os._exit(code)


def _exit_code(value: Any) -> int:
    """``sys.exit(value)``'s exit status."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value & 0xFF
    try:
        print(value, file=sys.stderr)
    except Exception:  # noqa: BLE001, S110
        pass
    return 1


def _flush() -> None:
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:  # noqa: BLE001, S110
            pass


def _open_fds() -> list[int]:
    try:
        return [int(fd) for fd in os.listdir('/proc/self/fd')]
    except OSError:
        return list(range(3, 256))


def _die_with(parent: int) -> None:
    """PR_SET_PDEATHSIG (SIGTERM) for this child; exit at once if the parent is gone already."""
    from eha_control.cli.bringup import die_with_parent

    die_with_parent()
    if os.getppid() != parent:
        os._exit(1)
