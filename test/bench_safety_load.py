"""Benchmark (not part of the test suite): a realtime ``eha run`` of 30 s with both cores
loaded by ``stress-ng --cpu 2``, counting every deadline miss of the plant loop and what the
safety layer did about it.

    .venv/bin/python test/bench_safety_load.py [--plant sim|emulator] [--duration 30]
        [--no-stress] [--domain 57] [--config stable|default]

Prints one JSON object: the plant node's summary counters (deadline misses = ticks more than
half a period late or skipping samples, missed samples, lost/late commands, watchdog trips,
the longest tick lateness, RTT percentiles) and the run's tracking metrics.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from safety_util import REPO, STABLE_SETS, env, params_with, write_params  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--plant', choices=('sim', 'emulator'), default='sim')
    ap.add_argument('--duration', type=float, default=30.0)
    ap.add_argument('--no-stress', action='store_true')
    ap.add_argument('--domain', type=int, default=57)
    ap.add_argument('--config', choices=('stable', 'default'), default='stable',
                    help="stable: paper.yaml + the tests' pole placement (ros_util."
                    'STABLE_SETS); default: config/eha.yaml')
    opts = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='eha_bench_load_'))
    if opts.config == 'default':
        values = params_with(('eha_sim.seed=1',), base=REPO / 'config' / 'eha.yaml')
    else:
        values = params_with(STABLE_SETS + ('eha_sim.seed=1',))
    pf = write_params(tmp / 'p.yaml', values)
    stress = None
    if not opts.no_stress:
        exe = shutil.which('stress-ng')
        if exe is None:
            print('stress-ng not found (apt-get install -y stress-ng)', file=sys.stderr)
            return 2
        stress = subprocess.Popen([exe, '--cpu', '2', '--timeout', f'{opts.duration + 60:g}s',
                                   '--quiet'], start_new_session=True)
        time.sleep(1.0)
    try:
        r = subprocess.run([sys.executable, '-m', 'eha_control.cli.main', 'run', '--params', str(pf),
                            '--plant', opts.plant, '--duration', str(opts.duration), '--json',
                            '--no-record', '--log-dir', str(tmp / 'logs')],
                           env=env(opts.domain), cwd=REPO, capture_output=True, text=True,
                           timeout=opts.duration + 180)
    finally:
        if stress is not None and stress.poll() is None:
            stress.send_signal(signal.SIGTERM)
            try:
                stress.wait(10)
            except subprocess.TimeoutExpired:
                stress.kill()
    try:
        m = json.loads(r.stdout)
    except ValueError:
        print(r.stderr[-3000:], file=sys.stderr)
        return 1
    s = json.loads((tmp / 'logs' / 'sim_summary.json').read_text())
    keys = ('samples', 'rate_hz', 'deadline_misses', 'missed_samples', 'max_tick_lateness_s',
            'lost_commands', 'late_commands', 'watchdog_trips', 'watchdog_samples',
            'last_trip_latency_s', 'rtt_p50_s', 'rtt_p99_s', 'rtt_max_s', 'saturated',
            'rejected_total', 'driver_faults', 'fault_samples')
    out = {'plant': opts.plant, 'config': opts.config, 'stress': not opts.no_stress,
           'duration_s': opts.duration,
           'exit_code': r.returncode, 'status': m.get('status'),
           **{k: s.get(k) for k in keys},
           'rms_e1_m': m.get('rms_e1_m'), 'stable': m.get('stable'),
           'cpu_percent': m.get('cpu_percent')}
    print(json.dumps(out, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
