"""``eha_reference`` node: streams ``eha_control.core.reference.make_reference`` as previews.

Each ``reference`` message carries ``preview`` points (x1d and three derivatives) on the sample
grid, from its stamp on: point i is at stamp + i / rate.

* realtime (``use_sim_time: false``): the profile's t = 0 is the stamp of the first
  ``joint_states`` sample (so plant and reference share one timeline and one grid); from then
  a wall-clock timer at ``rate_hz`` publishes the preview that starts at the current sample,
  every ``publish_every`` samples (default ``preview // 2``, see below).
* lockstep (``use_sim_time: true``): t = 0 is sim time 0 and ``/clock`` ticks drive the
  stream: the preview from tick j is published when j has advanced by ``publish_every``
  samples since the last one, and again when a tick is re-published (the sim's start-up
  handshake).

Every sample of the timeline is covered at the rate either way; ``publish_every`` only says
how often a fresh preview goes out.  The default, ``preview // 2``, is a CPU decision: a
20-point ``JointTrajectory`` costs ~40 us to publish and ~130 us to deserialise in rclpy, so
one per sample costs ~30 % of a core in this node and ~15 % in the controller (measured on
the 2-core target), which is what a 3-process 1 kHz loop cannot spare; ``publish_every: 1``
restores one message per sample.  The controller therefore always finds its point on the grid as
  long as ``delay_comp + lead_s * rate <= preview - preview // 2 + 1`` (it waits, and says
  so, otherwise).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from builtin_interfaces.msg import Duration
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectoryPoint

from eha_control import params as P
from eha_control.params.node_local import REFERENCE_EXTRAS
from eha_control.ros.parameters import declare_extras, declare_schema, guard_live_changes
from eha_control.ros.runtime import diagnostic_array, run_node, take_clock
from eha_msgs_py import contract as C

__all__ = ['ReferenceNode', 'main']

SECTION = 'eha_reference'
EXTRAS = REFERENCE_EXTRAS  #: node-local parameters (eha_control.params.node_local)


class ReferenceNode(Node):
    def __init__(self, args: Sequence[str] | None = None, **kwargs: Any) -> None:
        super().__init__('eha_reference', **kwargs)
        self.values = declare_schema(self, SECTION, args, EXTRAS)
        self.extra = declare_extras(self, EXTRAS, args)
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.exit_code = 0
        v = self.values
        self.joint = v['joint_name']
        self.reference = P.reference_from(v)
        self.dt = 1.0 / v['rate_hz']
        self.dt_ns = round(1e9 / v['rate_hz'])
        self.epoch_ns: int | None = 0 if self.lockstep else None
        self.last_j = -1
        guard_live_changes(self, SECTION, self._apply)
        self.pub = self.create_publisher(C.REFERENCE.type, C.REFERENCE.name,
                                         C.REFERENCE.writer_qos())
        self._alloc(v['preview'])
        self.published = 0
        self.pub_diag = self.create_publisher(C.DIAGNOSTICS.type, C.DIAGNOSTICS.name,
                                              C.DIAGNOSTICS.qos())
        self._diag_timer = self.create_timer(
            1.0, lambda: self.pub_diag.publish(diagnostic_array(
                self, 'streaming' if self.published else 'waiting for the first sample',
                {'previews': self.published, 'last_start_sample': self.last_j,
                 'profile': self.values['profile']})),
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.timer = None
        self.sub_first = None
        if self.lockstep:
            # one /clock reader, not two: the time source's own subscription is replaced by
            # this one, which also sets the node clock (rclpy 7.1.6 has no public switch)
            self._set_clock = take_clock(self)
            self.sub_clock = self.create_subscription(C.CLOCK.type, C.CLOCK.name,
                                                      self._on_clock, C.CLOCK.qos())
        else:
            self.sub_first = self.create_subscription(C.JOINT_STATES.type,
                                                      C.JOINT_STATES.name, self._on_first,
                                                      C.JOINT_STATES.qos())
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "realtime"}: profile {v["profile"]}, '
            f'{v["preview"]} points per message at {v["rate_hz"]:g} Hz')

    def _alloc(self, preview: int) -> None:
        msg = C.JointTrajectory()
        msg.joint_names = [self.joint]
        pts = []
        for i in range(preview):
            pt = JointTrajectoryPoint()
            off = i * self.dt_ns
            pt.time_from_start = Duration(sec=off // 1_000_000_000, nanosec=off % 1_000_000_000)
            pts.append(pt)
        msg.points = pts
        self._msg = msg
        self._pts = pts

    def _apply(self, changed: dict[str, Any]) -> None:
        self.values.update(changed)
        self.reference = P.reference_from(self.values)
        if 'preview' in changed:
            self._alloc(self.values['preview'])
        self.get_logger().info(f'parameters changed: {changed}')

    def _on_first(self, msg: Any) -> None:
        if self.epoch_ns is not None:
            return
        try:  # the profile's t = 0: only from a valid, current sample
            stamp = C.read_state(msg, self.values['joint_name'])[0]
            C.check_stamp(stamp, self.get_clock().now().nanoseconds, C.JOINT_STATES.name,
                          max_age_ns=1_000_000_000, future_ns=1_000_000_000)
        except C.ContractError as exc:
            self.rejected = getattr(self, 'rejected', 0) + 1
            if self.rejected <= 10 or self.rejected % 1000 == 0:  # (only until the first)
                self.get_logger().warning(f'rejected joint_states ({self.rejected} so far): '
                                          f'{exc}')
            return
        self.epoch_ns = stamp
        self.get_logger().info(f'profile t = 0 at the first joint_states sample '
                               f'({self.epoch_ns * 1e-9:.6f} s)')
        self.publish_from(0)
        # one timer per stride (not per sample): the preview's start is taken from the clock
        self.timer = self.create_timer(self.stride * self.dt_ns * 1e-9, self._on_tick)

    @property
    def stride(self) -> int:
        n = self.extra['publish_every']
        if n <= 0:
            n = max(1, len(self._pts) // 2)
        return min(n, len(self._pts))

    def _on_tick(self) -> None:
        if self.sub_first is not None:  # not from its own callback (EventsExecutor)
            sub, self.sub_first = self.sub_first, None
            self.destroy_subscription(sub)
        j = (self.get_clock().now().nanoseconds - (self.epoch_ns or 0)) // self.dt_ns
        if j > self.last_j:  # the timer sets the cadence
            self.publish_from(j)

    def _on_clock(self, msg: Any) -> None:
        self._set_clock(msg)
        j = C.time_to_ns(msg.clock) // self.dt_ns
        if self.last_j < 0 or j == self.last_j or j >= self.last_j + self.stride:
            self.publish_from(j)

    def publish_from(self, j: int) -> None:
        """Publish the preview whose first point is sample ``j``."""
        sample, dt = self.reference.sample, self.dt
        for i, pt in enumerate(self._pts):
            r0, r1, r2, r3 = sample((j + i) * dt)
            pt.positions = [r0]
            pt.velocities = [r1]
            pt.accelerations = [r2]
            pt.effort = [r3]
        self._msg.header.stamp = C.ns_to_time((self.epoch_ns or 0) + j * self.dt_ns)
        self.pub.publish(self._msg)
        self.published += 1
        self.last_j = j


def main(args: list[str] | None = None) -> int:
    return run_node(lambda args: ReferenceNode(args=args), args, 'eha_reference')


if __name__ == '__main__':
    sys.exit(main())
