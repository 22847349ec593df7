"""The plant as a lifecycle node (``eha_sim.ros.sim_node``, module doc "Lifecycle").

A real sim process with ``autostart: false`` (realtime), the test acting as its controller
and as its lifecycle manager through the real services (``/eha_sim/get_state``,
``/eha_sim/change_state``): every transition, the state after each, no current before
activate, 0 A latched (source SAFE) after deactivate while the samples go on.  And in one
process (no other node): the node's own callbacks, commands refused before activate, a
transition the state does not have answered ``success: false``.
"""

from __future__ import annotations

import json
import time

import pytest

from eha_msgs_py import contract as C
import safety_util
from ros_util import REPO, NodeProcess, params_with, poll, series_points, write_params

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

SAFE = 4  #: eha_sim.horizon.SAFE: the source of a sample in the safe state


class _Listener(safety_util.Listener):
    DOMAINS = range(10, 30)  # (the conftest ``domain`` fixture's range)


def _applied(lis, since_ns=0):
    """{stamp: (current, source)} of the applied_current samples received since ``since_ns``."""
    return series_points(m for t, m in lis.get(C.APPLIED_CURRENT.name) if t >= since_ns)


def test_every_lifecycle_transition_through_the_services(tmp_path, domain):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    pf = write_params(tmp_path / 'p.yaml', params_with(('eha_sim.seed=2',),
                                                       base=REPO / 'config' / 'eha.yaml'))
    summary = tmp_path / 'summary.json'
    sim = NodeProcess('eha_sim', ['--ros-args', '--params-file', str(pf),
                                  '-p', 'use_sim_time:=false', '-p', 'autostart:=false',
                                  '-p', f'summary_file:={summary}'], domain, tmp_path)
    try:
        with _Listener(domain, [C.APPLIED_CURRENT, C.DIAGNOSTICS]) as lis:
            r = safety_util.Responder(lis)
            r.u = 0.002
            get = lis.node.create_client(GetState, '/eha_sim/get_state')
            change = lis.node.create_client(ChangeState, '/eha_sim/change_state')
            assert change.wait_for_service(timeout_sec=20.0), sim.output()[-2000:]
            assert get.wait_for_service(timeout_sec=5.0)

            def call(client, req):
                fut = client.call_async(req)
                assert poll(fut.done, 10.0), f'no answer to {req}'
                return fut.result()

            def state():
                return call(get, GetState.Request()).current_state.label

            def go(label):
                return call(change, ChangeState.Request(transition=Transition(label=label)))

            def diag():
                return safety_util.diag_values(lis.msgs(C.DIAGNOSTICS.name), 'eha_sim')

            # unconfigured: a command is refused, nothing is published or applied
            assert state() == 'unconfigured'
            # not transitions of 'unconfigured', by label and by id (rclpy 7.1.6 raises out
            # of the service for the id: the node answers, and lives on)
            assert not go('activate').success
            bad = Transition(id=Transition.TRANSITION_ACTIVATE)
            assert not call(change, ChangeState.Request(transition=bad)).success
            assert sim.proc.poll() is None and state() == 'unconfigured'
            for i in range(5):
                r.pub.publish(r.command((i + 1) * 1_000_000, 0.04))
                time.sleep(0.01)
            assert poll(lambda: int(diag().get('rejected_inactive', 0)) >= 5), diag()
            assert diag()['lifecycle_state'] == 'unconfigured'

            assert go('configure').success and state() == 'inactive'
            time.sleep(0.5)  # inactive: still no sample (the loop starts on activate)
            assert not lis.get(C.APPLIED_CURRENT.name), 'samples before activate'

            assert go('activate').success and state() == 'active'
            assert poll(lambda: 0.002 in {u for u, _ in _applied(lis).values()}, 10.0), (
                sim.output()[-2000:])
            first = min(_applied(lis))
            assert _applied(lis)[first][0] == 0.0  # (idle until the first horizon)

            def latched():
                assert go('deactivate').success and state() == 'inactive'
                t = time.time_ns() + 50_000_000  # (observation messages hold 20 samples)
                assert poll(lambda: len(_applied(lis, t)) >= 100), 'no samples when inactive'
                after = set(_applied(lis, t).values())
                assert after == {(0.0, SAFE)}, after  # 0 A, latched, every sample SAFE

            latched()
            assert go('activate').success and state() == 'active'
            t = time.time_ns() + 50_000_000
            assert poll(lambda: (0.002, 0.0) in set(_applied(lis, t).values())
                         or (0.002, 1.0) in set(_applied(lis, t).values())), 'not enabled again'
            latched()
            d = diag()
            assert int(d['rejected_inactive']) > 5, d  # the commands while inactive, too

            assert go('cleanup').success and state() == 'unconfigured'
            assert go('shutdown').success
        code = sim.wait(10.0)
    finally:
        sim.stop()
    out = sim.output()
    assert code == 0, out[-3000:]
    assert 'Traceback' not in out and 'refused in state unconfigured' in out
    for text in ('configured (unconfigured -> inactive)', 'active: the valve is enabled',
                 'inactive: 0 A, latched', 'cleaned up', 'shut down from unconfigured'):
        assert text in out, text
    s = json.loads(summary.read_text())
    assert s['samples_safe'] > 0 and s['rejected_inactive'] > 5, s
    print(json.dumps({k: s[k] for k in ('samples_published', 'samples_safe', 'samples_fresh',
                                        'rejected_inactive')}))


def test_lifecycle_callbacks_in_one_process(tmp_path, domain):
    """The node's own transitions, no other process: 0 A (the device disabled) in every
    state but active, commands refused before activate, an impossible transition answered
    ``success: false``; ``autostart`` walks to active from the wait timer."""
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.context import Context
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.serialization import serialize_message

    from eha_sim.ros.sim_node import SimNode

    ok = TransitionCallbackReturn.SUCCESS
    pf = write_params(tmp_path / 'p.yaml', params_with(base=REPO / 'config' / 'eha.yaml'))
    for autostart in (False, True):
        args = ['--ros-args', '--params-file', str(pf), '-p',
                f'autostart:={str(autostart).lower()}']
        ctx = Context()
        rclpy.init(args=args, context=ctx, domain_id=domain)
        node = SimNode(args=args, context=ctx)
        try:
            assert node.lifecycle_state == 'unconfigured' and node.device.disabled
            if autostart:
                node._check_start()  # (the wait timer's first call)
                assert node.lifecycle_state == 'active' and not node.device.disabled
                continue
            cmd = serialize_message(C.make_horizon(1_000_000, node.joint, [(1_000_000, 0.04)]))
            node._on_command(cmd)
            assert node.safety.counters.rejected == {'inactive': 1}
            assert node.trigger_configure() == ok and node.lifecycle_state == 'inactive'
            assert node.driver_open and node.device.disabled and not node.active
            node._check_start()  # not active: the loop does not start
            assert not node.started
            bad = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
            res = node._service_change_state.callback(bad, ChangeState.Response())
            assert res.success is False and node.lifecycle_state == 'inactive'
            assert node.trigger_activate() == ok and node.lifecycle_state == 'active'
            assert node.active and not node.device.disabled
            assert node.trigger_deactivate() == ok and node.device.disabled
            assert node.trigger_activate() == ok and not node.device.disabled
            node.safety.estop(True)  # an e-stop latched while active ...
            node.driver.safe()
            assert node.trigger_deactivate() == ok and node.trigger_activate() == ok
            assert node.device.disabled  # ... still holds 0 A after re-activation
            node.safety.estop(False)
            node.safety.reset_estop()
            assert node.trigger_deactivate() == ok
            assert node.trigger_cleanup() == ok and not node.driver_open
            assert node.lifecycle_state == 'unconfigured'
            assert node.trigger_shutdown() == ok and node.lifecycle_state == 'finalized'
            assert node.finished and node.device.disabled
        finally:
            node.destroy_node()
            rclpy.shutdown(context=ctx)
