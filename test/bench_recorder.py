"""Benchmark (not a test): eha_recorder's CPU, lag and completeness on the series topics.

    PYTHONPATH=. .venv/bin/python test/bench_recorder.py [--seconds 10] [--batches 1,5]
        [--hog] [--kill]

Starts the recorder and ``rate_publisher.py`` as real processes on a private domain and
namespace: the four series topics at 1 kHz in messages of M samples, one horizon per message
on ``valve_command`` and ``joint_states`` every 20th message (what a run records).  For each
M it reads the recorder's utime + stime from /proc over the publishing window (% of one core)
and the publisher's, checks every sample sent is in the bag, and takes the lag from the
recorder's summary.  ``--hog``: the same at the last M with the recorder's CPU shared by a
SCHED_FIFO 50 process busy 60 % of the time (a loop node) and a busy normal process, once with
the recorder under normal scheduling and once under SCHED_FIFO 40 (what ``eha run`` gives it
beside real-time nodes); runs 2 x 5 s of real-time load on one CPU.  ``--kill``: SIGKILL mid-run,
then ``eha bag repair``: what is lost.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from recording_helpers import (  # noqa: E402
    Procs,
    bag_samples,
    cpu_seconds,
    free_domain,
    namespace,
    read_json_line,
    recorder_summary,
    ros_env,
    start_publisher,
    start_recorder,
)

TOPICS = ('joint_state_series,applied_current,controller_state,sim/ground_truth,'
          'valve_command,joint_states')


def cpu_run(tmp: Path, seconds: float, batch: int, domain: int, *, fifo: int = 0,
            pin: int | None = None, pub_pin: int | None = None) -> dict[str, Any]:
    """One recording of ``seconds`` of samples at ``batch`` samples per message."""
    procs = Procs()
    bag = tmp / f'bag_m{batch}_fifo{fifo}_pin{pin}'
    try:
        env, ns = ros_env(domain), namespace()
        rec = start_recorder(procs, env, ns, bag, tmp / 'rec.log', 'match_timeout_s:=0.5',
                             f'overrides:=eha_sim.samples_per_message={batch}',
                             f'realtime_priority:={fifo}')
        if pin is not None:
            os.sched_setaffinity(rec.pid, {pin})  # (the threads it starts inherit it)
        pub = start_publisher(procs, env, ns, tmp / 'pub.log', '--batch', str(batch),
                              '--duration', str(seconds), '--topics', TOPICS)
        if pub_pin is not None:
            for tid in os.listdir(f'/proc/{pub.pid}/task'):
                os.sched_setaffinity(int(tid), {pub_pin})
        read_json_line(pub, 60.0)
        c0, p0, w0 = cpu_seconds(rec.pid), cpu_seconds(pub.pid), time.monotonic()
        read_json_line(pub, seconds + 60.0, published=True)  # the end of publishing
        c1, p1, w1 = cpu_seconds(rec.pid), cpu_seconds(pub.pid), time.monotonic()
        sent = read_json_line(pub, 60.0)
        pub.wait(timeout=10)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=20)
    finally:
        procs.close()
    got = {k: v[0] for k, v in bag_samples(bag).items()}
    s = recorder_summary(bag)
    lag = s['lag_s'] or {}
    return {
        'samples_per_message': batch,
        'recorder_scheduling': s['scheduling'],
        'window_s': round(w1 - w0, 3),
        'recorder_cpu_percent_of_one_core': round(100.0 * (c1 - c0) / (w1 - w0), 1),
        'publisher_cpu_percent_of_one_core': round(100.0 * (p1 - p0) / (w1 - w0), 1),
        'samples_sent': {t: n for t, n in sent['samples'].items() if n},
        'samples_missing': {t: n - got.get(t, 0) for t, n in sent['samples'].items() if n},
        'lag_ms': {k: round(lag[k] * 1e3, 2) for k in ('p50', 'p99', 'max') if k in lag},
        'bag_bytes': (bag / f'{bag.name}.mcap').stat().st_size,
    }


#: a stand-in for a SCHED_FIFO loop node that uses 60 % of its CPU: busy 0.6 ms of every 1 ms
_FIFO_LOOP = """
import os, time
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
while True:
    t = time.perf_counter()
    while time.perf_counter() - t < 6e-4:
        pass
    time.sleep(4e-4)
"""


def hog_runs(tmp: Path, seconds: float, batch: int, domain: int) -> list[dict[str, Any]]:
    """The recorder on a CPU shared with a SCHED_FIFO 50 process at 60 % (the loop) and a
    busy normal one (a build, stress-ng), the publisher on another CPU: the recorder under
    normal scheduling, then under SCHED_FIFO 40 (what eha run gives it)."""
    cpus = sorted(os.sched_getaffinity(0))
    cpu, other = cpus[-1], cpus[0]
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']),
            subprocess.Popen([sys.executable, '-c', _FIFO_LOOP])]
    try:
        for h in hogs:
            os.sched_setaffinity(h.pid, {cpu})
        return [dict(cpu_run(tmp, seconds, batch, domain, fifo=f, pin=cpu, pub_pin=other),
                     beside='SCHED_FIFO 50 at 60 % + a busy normal process on its CPU')
                for f in (0, 40)]
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def kill_run(tmp: Path, seconds: float, batch: int, domain: int, chunk: int,
             flush: float) -> dict[str, Any]:
    from eha_control.bag import repair

    procs = Procs()
    bag = tmp / f'kill_{chunk}'
    try:
        env, ns = ros_env(domain), namespace()
        rec = start_recorder(procs, env, ns, bag, tmp / 'rec_kill.log', f'chunk_bytes:={chunk}',
                             f'flush_period_s:={flush}', 'match_timeout_s:=0.5',
                             f'overrides:=eha_sim.samples_per_message={batch}')
        pub = start_publisher(procs, env, ns, tmp / 'pub_kill.log', '--batch', str(batch),
                              '--forever', '--topics', TOPICS)
        read_json_line(pub, 60.0)
        time.sleep(seconds)
        killed_at = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
        pub.send_signal(signal.SIGINT)
        read_json_line(pub, 20.0)
    finally:
        procs.close()
    res = repair(bag)
    # samples stamped between the newest one kept and the kill were published (1 kHz)
    lost = {t: max(0, (killed_at - (stamps[-1] + (batch - 1) * 10**6)) // 10**6)
            for t, (_n, stamps) in bag_samples(bag).items()}
    return {'chunk_bytes': chunk, 'flush_period_s': flush,
            'bytes_dropped_from_file': res['bytes_dropped'],
            'messages_recovered': res['messages'],
            'samples_lost_per_topic_at_kill': lost}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--batches', default='5,1', help='samples per message, comma-separated')
    ap.add_argument('--domain', type=int, default=None, help='default: a free one of 30-49')
    ap.add_argument('--hog', action='store_true')
    ap.add_argument('--kill', action='store_true')
    args = ap.parse_args()
    batches = [int(b) for b in args.batches.split(',')]
    domain = free_domain() if args.domain is None else args.domain
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out['cpu'] = [cpu_run(tmp, args.seconds, m, domain) for m in batches]
        if args.hog:
            out['hog'] = hog_runs(tmp, min(args.seconds, 5.0), batches[-1], domain)
        if args.kill:
            out['sigkill'] = [kill_run(tmp, 3.0, batches[0], domain, 65536, 0.2),
                              kill_run(tmp, 3.0, batches[0], domain, 16384, 0.1)]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
