"""One ROS domain per test, on a machine where other tests and other people run too: a
domain whose DDS ports nobody here has bound, claimed with a lock file in /tmp, so two test
processes (``make test``'s workers, another engineer's run) never take the same one.  Each
suite has its own range: 10-29 (conftest's ``domain``), 30-49 (the recorder tests), 70-89
(``eha bench``), 100-119 (the two-host tests)."""

from __future__ import annotations

import fcntl
from collections.abc import Sequence
from typing import IO


def claim(domains: Sequence[int], start: int) -> tuple[int, IO[str]]:
    """The first domain of ``domains`` from index ``start`` on (wrapping) with no DDS port
    of it bound here and its lock free: (domain, the held lock; ``release`` it)."""
    from eha_control.cli.bringup import bound_udp_ports, domain_in_use

    bound = bound_udp_ports()
    n = len(domains)
    for i in range(n):
        d = domains[(start + i) % n]
        if domain_in_use(d, bound):
            continue
        f = open(f'/tmp/eha_ros_test_domain_{d}.lock', 'w')  # noqa: SIM115 - held by caller
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        return d, f
    msg = f'no free ROS_DOMAIN_ID in {domains[0]}-{domains[-1]} on this host'
    raise RuntimeError(msg)


def release(lock: IO[str]) -> None:
    """Let another process claim the domain."""
    fcntl.flock(lock, fcntl.LOCK_UN)
    lock.close()
