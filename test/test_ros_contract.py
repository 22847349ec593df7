"""The running nodes honour the topic contract: node names, topics, types (graph API), and
their parameters carry descriptors with ranges and read_only flags (describe_parameters)."""

from __future__ import annotations

import time

import pytest

from ros_util import MODULES, PAPER, Listener, start_nodes, stop_all

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros

from eha_control import params as P  # noqa: E402
from eha_msgs_py import contract as C  # noqa: E402

#: node -> (published topics, subscribed topics), in lockstep mode
EXPECTED = {
    'eha_sim': ({C.JOINT_STATE_SERIES, C.JOINT_STATES, C.APPLIED_CURRENT, C.GROUND_TRUTH,
                 C.DIAGNOSTICS, C.CLOCK}, {C.VALVE_COMMAND, C.ESTOP}),
    'eha_controller': ({C.VALVE_COMMAND, C.CONTROLLER_STATE, C.DIAGNOSTICS},
                       {C.JOINT_STATE_SERIES, C.REFERENCE}),
    'eha_reference': ({C.REFERENCE, C.DIAGNOSTICS}, {C.CLOCK}),
}


def _abs(name: str) -> str:
    return name if name.startswith('/') else '/' + name


def _wait_graph(node, names, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        have = {n for n, _ in node.get_node_names_and_namespaces()}
        if names <= have:
            return have
        time.sleep(0.2)
    return {n for n, _ in node.get_node_names_and_namespaces()}


def test_nodes_topics_types_and_descriptors(tmp_path, domain):
    procs = start_nodes(MODULES, domain, PAPER, tmp_path, lockstep=True)
    try:
        with Listener(domain, []) as lis:
            node = lis.node
            have = _wait_graph(node, set(EXPECTED))
            assert set(EXPECTED) <= have, f'nodes seen: {have}'
            end = time.monotonic() + 20.0
            while True:
                problems = []
                for name, (pubs, subs) in EXPECTED.items():
                    got_pub = dict(node.get_publisher_names_and_types_by_node(name, '/'))
                    got_sub = dict(node.get_subscriber_names_and_types_by_node(name, '/'))
                    for t in pubs:
                        if t.type_name not in got_pub.get(_abs(t.name), []):
                            problems.append(f'{name} does not publish {t.name} [{t.type_name}]')
                    for t in subs:
                        if t.type_name not in got_sub.get(_abs(t.name), []):
                            problems.append(f'{name} does not subscribe {t.name}')
                if not problems or time.monotonic() > end:
                    break
                time.sleep(0.3)
            assert not problems, problems

            # descriptors: range, unit in the description, read_only
            from rcl_interfaces.srv import DescribeParameters

            cli = node.create_client(DescribeParameters, '/eha_controller/describe_parameters')
            assert cli.wait_for_service(timeout_sec=20.0)
            fut = cli.call_async(DescribeParameters.Request(names=['K1', 'rate_hz', 'mu']))
            end = time.monotonic() + 20.0
            while not fut.done() and time.monotonic() < end:
                time.sleep(0.05)
            assert fut.done()
            k1, rate, mu = fut.result().descriptors
            spec = P.SCHEMA['eha_controller']['K1']
            assert k1.floating_point_range and k1.floating_point_range[0].from_value == 0.0
            assert '[1/s]' in k1.description and not k1.read_only
            assert spec.description in k1.description
            assert rate.read_only
            assert mu.integer_range[0].step == 2
    finally:
        codes = stop_all(procs)
    assert codes == {n: 0 for n in EXPECTED}, codes
