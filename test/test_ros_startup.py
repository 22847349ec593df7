"""The start-up handshake's reader side: the controller and the reference subscribe to
``joint_state_series`` only once their participant has discovered a writer of it.

A reader created before its participant knows the writer drops that writer's first messages
until discovery catches up: a fresh-clone CI run lost the first 150 ms of commands that way.
Here the test plays the plant's side of the graph: a ``valve_command`` reader (the plant's)
and no ``joint_state_series`` writer at first.  The two real node processes, with the
handshake on (``wait_for_readers:=0``, as ``eha run`` starts them), must not subscribe to
the series while no writer of it exists; once the test creates one, both do.
"""

from __future__ import annotations

import time

import pytest

from ros_util import Listener, params_with, poll, start_nodes, stop_all, write_params

pytest.importorskip('rclpy')

from eha_msgs_py import contract as C  # noqa: E402

pytestmark = pytest.mark.ros

NODES = ('eha_controller', 'eha_reference')


def _series_readers(lis: Listener) -> set[str]:
    """The nodes with a subscription to ``/joint_state_series``, as the graph shows them."""
    infos = lis.node.get_subscriptions_info_by_topic('/' + C.JOINT_STATE_SERIES.name)
    return {i.node_name for i in infos}


def test_the_series_is_subscribed_only_once_its_writer_is_known(tmp_path, domain):
    pf = write_params(tmp_path / 'p.yaml', params_with())
    handshake = ['-p', 'wait_for_readers:=0']
    with Listener(domain, [C.VALVE_COMMAND]) as lis:  # the plant's command reader
        procs = start_nodes(NODES, domain, pf, tmp_path, lockstep=False,
                            extra={n: handshake for n in NODES})
        try:
            # every other condition holds: the controller's command writer has its reader,
            # the reference's writer the controller's reader (both nodes are in the graph)
            assert poll(lambda: lis.node.count_publishers('/' + C.VALVE_COMMAND.name) >= 1
                         and lis.node.count_publishers('/' + C.REFERENCE.name) >= 1
                         and lis.node.count_subscribers('/' + C.REFERENCE.name) >= 1, 30.0), \
                {n: p.output()[-1500:] for n, p in procs.items()}
            time.sleep(1.5)  # 150 checks of each node's 10 ms start-up timer
            early = _series_readers(lis)
            series = lis.node.create_publisher(C.JOINT_STATE_SERIES.type,
                                               C.JOINT_STATE_SERIES.name,
                                               C.JOINT_STATE_SERIES.qos())
            late = poll(lambda: set(NODES) <= _series_readers(lis), 20.0)
            after = _series_readers(lis)
            lis.node.destroy_publisher(series)
        finally:
            codes = stop_all(procs)
    logs = {n: p.output() for n, p in procs.items()}
    assert not early & set(NODES), (early, logs)  # no writer known: nobody subscribed
    assert late, (after, logs)  # a writer known: both did
    for n in NODES:
        assert 'subscribed to joint_state_series' in logs[n], logs[n][-1500:]
    assert codes == {n: 0 for n in NODES}, logs
