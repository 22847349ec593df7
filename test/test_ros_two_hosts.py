"""The plant on one host, the control side on another (issue 13): two network namespaces.

The test makes two namespaces joined by a veth pair with their own addresses (10.213.0.1 and
.2, a multicast route on each for DDS discovery) and removes them afterwards, also when it
fails; it is skipped, saying why, where namespaces cannot be made.  In them, exactly what a
user types on two hosts (README "Two hosts"), 5 s realtime with config/eha.yaml:

    ip netns exec A  eha run --only plant   --duration 5 ...
    ip netns exec B  eha run --only control --duration 5 --bag DIR ...

with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (Fast DDS
would otherwise use shared memory between two namespaces of one kernel: /dev/shm is shared),
and the veth's packet counters before and after show the run's traffic crossed the link.  The
same pair of commands runs first in this namespace (localhost, Fast DDS's default transports):
the one-host run the figures are compared with.

Both runs use ``--realtime-priority 50`` (SCHED_FIFO for the plant and the controller, as
``make demo`` does): on this shared 2-core VM the loop otherwise competes with other people's
work and the comparison of two runs measures that.

Always asserted: both sides complete; every planned sample published; the bag complete (its
``joint_state_series`` samples = the plant's published count); the traffic on the veth; one
commander and no refusal but ``stale``.  What the machine decides — every sample covered and
the RMS within 2x the one-host run's — is judged when the grid probe shows the machine left the
loop its cores (``realtime_util``), else the test warns (``RealtimeNotJudged``) with the
figures.  The netem step (2 ms delay, 1 % loss on the link) runs where the kernel has netem and
prints its figures (a benchmark, no bound); this kernel has none, which the test prints.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest

from realtime_util import (CpuWindow, RealtimeNotJudged, allowed_missed_fraction,
                           machine_can_run_the_loop,
                           probe_result, start_probe)
from two_hosts_util import Netns, bag_figures, claim_domain, run_sides, side_env

pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.slow]

DURATION = 5.0
PLANNED = round(DURATION * 1000.0) + 1
ARGS = ['--duration', str(DURATION), '--seed', '3', '--realtime-priority', '50']
NETEM = ('delay', '2ms', 'loss', '1%')


def _pair(domain: int, bag: Path, *, ns: Netns | None = None) -> dict:
    env = (side_env(domain) if ns is None else
           side_env(domain, discovery='SUBNET', udp_only=True))
    probe: dict = {}
    link: dict = {}

    def during(running):
        if ns is not None:
            link['before'] = {n: ns.counters(n) for n in (ns.a, ns.b)}
        if running.looping.wait(90.0):
            p = start_probe(DURATION - 1.5)
            window = CpuWindow()
            probe.update(probe_result(p, 60.0))
            probe.update(window.result())

    pair = run_sides(ARGS, [*ARGS, '--bag', str(bag)], plant_env=env, control_env=env,
                     plant_prefix=[] if ns is None else ns.prefix(ns.a),
                     control_prefix=[] if ns is None else ns.prefix(ns.b),
                     timeout=150.0, during=during)
    if ns is not None:
        link['after'] = {n: ns.counters(n) for n in (ns.a, ns.b)}
    return {'pair': pair, 'probe': probe, 'link': link,
            'bag': bag_figures(bag) if bag.is_dir() else {}}


def _figures(r: dict) -> dict:
    p = r['pair'].plant
    return {'rms_e1_m': r['bag'].get('rms_e1_m'),
            **{k: p.get(k) for k in ('samples_published', 'samples_fresh', 'samples_buffered',
                                     'samples_uncovered', 'watchdog_trips', 'rtt_p50_s',
                                     'rtt_p99_s', 'rejected_total', 'rate_hz',
                                     'realtime_priority_applied')},
            'bag_samples': r['bag'].get('samples'),
            'plant_clock_ahead_s': (r['pair'].control.get('reference') or {}).get(
                'plant_clock_ahead_s'),
            'probe_missed_fraction': r['probe'].get('missed_fraction'),
            'probe_free_cores': (min(r['probe']['cap_cores'],
                                     r['probe']['cores'] - r['probe']['others_cores'])
                                 if r['probe'] else None)}


def _check_run(r: dict, what: str) -> None:
    p, c = r['pair'].plant, r['pair'].control
    where = f'{what}: {_figures(r)}'
    assert p.rc == 0 and c.rc == 0, (p.why(), c.why(), where)
    assert p.get('status') == c.get('status') == 'complete', where
    assert p.get('samples_published') == PLANNED, where
    assert c.get('samples_published') == PLANNED, where  # the plant's /diagnostics, over DDS
    assert p.get('commander_changes') == 1, where
    assert p.get('rejected_total', 0) == p.get('rejected_stale', 0), (where, p.result)
    # the bag complete: every published sample of joint_state_series is in it
    assert r['bag'].get('bag_intact') is True, (where, r['bag'])
    assert r['bag']['samples'] == p.get('samples_published'), (where, r['bag'])
    assert r['bag']['rms_e1_m'] is not None, (where, r['bag'])


def test_plant_and_control_side_in_two_namespaces(tmp_path: Path):
    why = Netns.why_not()
    if why:
        pytest.skip(f'cannot make network namespaces here: {why}')
    with claim_domain() as domain:
        one = _pair(domain, tmp_path / 'one_host')
        with Netns() as ns:
            two = _pair(domain, tmp_path / 'two_ns', ns=ns)
            netem_why = ns.netem(NETEM)
            netem = None if netem_why else _pair(domain, tmp_path / 'netem', ns=ns)
    figures = {'one_host': _figures(one), 'two_namespaces': _figures(two),
               'two_namespaces_link': two['link'],
               'netem': (_figures(netem) if netem else f'skipped: tc qdisc netem: {netem_why}')}
    print(json.dumps(figures, indent=1))
    _check_run(one, 'one host')
    _check_run(two, 'two namespaces')
    # the run's traffic went through the veth: the series one way, the commands the other
    moved = {n: {k: two['link']['after'][n][k] - two['link']['before'][n][k]
                 for k in two['link']['after'][n]} for n in two['link']['after']}
    plant_ns, control_ns = sorted(moved)  # (eha<tag>a, eha<tag>b)
    assert moved[plant_ns]['tx_packets'] >= PLANNED // 5, moved  # >= one per message
    assert moved[plant_ns]['tx_bytes'] >= 1_000_000, moved  # the series, truth, applied ...
    assert moved[control_ns]['tx_packets'] >= PLANNED // 5, moved  # >= one per command
    assert moved[control_ns]['tx_bytes'] >= 300_000, moved
    if netem is not None:  # a benchmark figure only: the loop over 2 ms and 1 % loss
        assert netem['pair'].plant.get('samples_published') == PLANNED, figures['netem']
    judged = [machine_can_run_the_loop(r['probe']) for r in (one, two) if r['probe']]
    if len(judged) < 2 or not all(ok for ok, _ in judged):
        why = '; '.join(w for ok, w in judged if not ok) or 'no probe result'
        warnings.warn(RealtimeNotJudged(f'{why}: {figures}'), stacklevel=1)
        return
    f1, f2 = figures['one_host'], figures['two_namespaces']
    # every sample covered by a command, but for what this machine's stalls take beside a
    # probe sleeping to the same grid in the same run (a trip is 0 A for ~10 ms: realtime_util)
    assert f2['samples_uncovered'] <= allowed_missed_fraction(two['probe']) * PLANNED, figures
    if f1['samples_uncovered'] or f2['samples_uncovered']:
        # a trip costs 50-300 um of RMS on its own: the two runs compare only without one
        warnings.warn(RealtimeNotJudged(f'RMS not compared (a run tripped): {figures}'),
                      stacklevel=1)
        return
    assert f2['rms_e1_m'] <= 2.0 * f1['rms_e1_m'], figures
