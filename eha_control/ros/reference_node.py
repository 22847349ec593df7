"""``eha_reference`` node: streams ``eha_control.core.reference.make_reference`` as previews.

Each ``reference`` message carries ``preview`` points (x1d and three derivatives) on the sample
grid, from its stamp on: point i is at stamp + i / rate.

* realtime (``use_sim_time: false``): the profile's t = 0 is the stamp of the first
  ``joint_state_series`` sample (so plant and reference share one timeline and one grid); from then
  a timer publishes the preview that starts at the plant's current sample, every
  ``publish_every`` samples (default ``preview // 2``, see below).  The plant's current
  sample is taken from the plant's own stamps against this host's receipt times
  (``eha_control.core.remote_clock.RemoteClock``: the first ``joint_state_series`` message,
  then every ``joint_states`` one), never from this node's clock, so a plant on another host
  whose clock is off by any amount within ``clock_tolerance`` gets the same previews.  That
  first sample is refused (and the next one waited for) when its stamp is further than
  ``clock_tolerance`` from this node's clock: a sample from a plant long gone, or hosts
  whose clocks disagree that much.
* lockstep (``use_sim_time: true``): t = 0 is sim time 0 and ``/clock`` ticks (one per
  message of samples) drive the stream: the preview from tick j is published when j has
  advanced by ``publish_every`` samples since the last one, and again when a tick is
  re-published (the sim's start-up handshake).

Every sample of the timeline is covered at the rate either way; ``publish_every`` only says
how often a fresh preview goes out (default ``preview // 2``: a CPU decision).  The
controller's horizon needs the points from its newest sample + ``delay_comp`` on, for
``horizon`` samples (and ``lead_s``): it finds them on the grid while
``delay_comp + horizon + lead_s * rate + publish_every + samples_per_message <= preview``
(it waits, and says so, otherwise).  The previews go out as bytes from a precompiled CDR
writer (``eha_msgs_py.cdr.TrajectoryCdr``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from eha_control import params
from eha_control.core.remote_clock import RemoteClock
from eha_control.params.node_local import REFERENCE_EXTRAS
from eha_control.ros.parameters import declare_extras, declare_schema, guard_live_changes
from eha_control.ros.runtime import diagnostic_array, run_node, take_clock, writer_known
from eha_msgs_py import cdr
from eha_msgs_py import contract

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
        self.reference = params.reference_from(v)
        self.dt = 1.0 / v['rate_hz']
        self.dt_ns = round(1e9 / v['rate_hz'])
        self.epoch_ns: int | None = 0 if self.lockstep else None
        self.last_j = -1
        #: realtime: the plant's clock on this host's monotonic one (from stamps and receipts)
        self.plant_clock = RemoteClock()
        self.sub_sync = None
        guard_live_changes(self, SECTION, self._apply)
        self.pub = self.create_publisher(contract.REFERENCE.type, contract.REFERENCE.name,
                                         contract.REFERENCE.writer_qos())
        self._alloc(v['preview'])
        self.published = 0
        self.pub_diag = self.create_publisher(contract.DIAGNOSTICS.type, contract.DIAGNOSTICS.name,
                                              contract.DIAGNOSTICS.qos())
        self._diag_timer = self.create_timer(
            1.0, lambda: self.pub_diag.publish(diagnostic_array(
                self, 'streaming' if self.published else 'waiting for the first sample',
                {'previews': self.published, 'last_start_sample': self.last_j,
                 'profile': self.values['profile'],
                 'plant_clock_ahead_s': self._plant_clock_ahead(),
                 'plant_clock_observations': self.plant_clock.observations,
                 'plant_clock_refused': self.plant_clock.refused})),
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.timer = None
        self.sub_first = None
        self.sub_clock = None
        if self.lockstep:
            # one /clock reader, not two: the time source's own subscription is replaced by
            # this one, which also sets the node clock (rclpy 7.1.6 has no public switch)
            self._set_clock = take_clock(self)
        #: start-up handshake (wait_for_readers >= 0): the input (/clock or the first
        #: joint_state_series) is subscribed only once reference has its readers; -1: at once
        self._handshake = int(self.extra['wait_for_readers'])
        self._ready_timer = None
        self._t0 = time.monotonic()
        if self._handshake < 0:
            self._subscribe_input()
        else:
            self._ready_timer = self.create_timer(
                0.01, self._check_ready, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "realtime"}: profile {v["profile"]}, '
            f'{v["preview"]} points per message at {v["rate_hz"]:g} Hz')

    def _subscribe_input(self) -> None:
        if self.lockstep:
            self.sub_clock = self.create_subscription(contract.CLOCK.type, contract.CLOCK.name,
                                                      self._on_clock, contract.CLOCK.qos())
        else:
            self.sub_first = self.create_subscription(
                contract.JOINT_STATE_SERIES.type, contract.JOINT_STATE_SERIES.name,
                self._on_first, contract.JOINT_STATE_SERIES.qos(), raw=True)

    def _check_ready(self) -> None:
        if self._ready_timer is None or self._ready_timer.is_canceled():
            return
        n = self.pub.get_subscription_count()
        if n < 1 + self._handshake:
            return
        # the input's writer discovered too (the graph holds it, so the subscription matches
        # it when created): a reader created before drops the first samples until discovery
        # catches up, and t = 0 comes from a late one
        what = contract.CLOCK if self.lockstep else contract.JOINT_STATE_SERIES
        if not writer_known(self, what.name):
            return
        self._ready_timer.cancel()  # (not destroyed inside its own callback)
        self._subscribe_input()
        self.get_logger().info(f'start-up: reference has {n} readers, '
                               f'{time.monotonic() - self._t0:.2f} s after start: subscribed '
                               f'to {what.name}')

    def _alloc(self, preview: int) -> None:
        self._writer = cdr.TrajectoryCdr([self.joint], (1, 1, 1, 1), preview)
        self._offsets = [i * self.dt_ns for i in range(preview)]
        self.preview = preview

    def _apply(self, changed: dict[str, Any]) -> None:
        self.values.update(changed)
        self.reference = params.reference_from(self.values)
        if 'preview' in changed:
            self._alloc(self.values['preview'])
        self.get_logger().info(f'parameters changed: {changed}')

    def _on_first(self, data: bytes) -> None:
        rx = time.monotonic_ns()
        if self.epoch_ns is not None:
            return
        tolerance = int(self.extra['clock_tolerance'] * 1e9)
        try:  # the profile's t = 0: only from a valid, current sample
            samples = cdr.read_state_series_cdr(data, self.values['joint_name'])
            stamp = samples[0][0]
            contract.check_stamp(stamp, self.get_clock().now().nanoseconds,
                                 contract.JOINT_STATE_SERIES.name,
                                 max_age_ns=tolerance, future_ns=tolerance)
        except contract.ContractError as exc:
            self.rejected = getattr(self, 'rejected', 0) + 1
            if self.rejected <= 10 or self.rejected % 1000 == 0:  # (only until the first)
                self.get_logger().warning(f'rejected joint_state_series ({self.rejected} so '
                                          f'far): {exc}')
            return
        self.epoch_ns = stamp
        self.plant_clock.observe(samples[-1][0], rx)  # (sent when its newest sample was due)
        # the first preview before anything else: the controller answers no message before it
        self.publish_from(0)
        self.get_logger().info(
            f'profile t = 0 at the first joint_state_series sample ({self.epoch_ns * 1e-9:.6f} '
            f's; the plant clock is {(stamp - self.get_clock().now().nanoseconds) * 1e-3:+.0f} '
            'us from this node\'s, latency included)')
        # the plant's clock from now on: every joint_states (the newest sample, 50 Hz)
        self.sub_sync = self.create_subscription(
            contract.JOINT_STATES.type, contract.JOINT_STATES.name, self._on_sync,
            contract.JOINT_STATES.qos(), raw=True)
        # one timer per stride (not per sample): the preview's start is taken from the clock
        self.timer = self.create_timer(self.stride * self.dt_ns * 1e-9, self._on_tick)

    @property
    def stride(self) -> int:
        n = self.extra['publish_every']
        if n <= 0:
            n = max(1, self.preview // 2)
        return min(n, self.preview)

    def _on_tick(self) -> None:
        if self.sub_first is not None:  # not from its own callback (EventsExecutor)
            sub, self.sub_first = self.sub_first, None
            self.destroy_subscription(sub)
        now = self.plant_clock.now(time.monotonic_ns())  # the plant's time, on its clock
        j = self._first_or((now - (self.epoch_ns or 0)) // self.dt_ns)
        if j > self.last_j:  # the timer sets the cadence
            self.publish_from(j)

    def _plant_clock_ahead(self) -> float | None:
        """How far the plant's clock is ahead of this node's [s] (less the smallest latency)."""
        if self.plant_clock.offset_ns is None:
            return None
        plant = self.plant_clock.now(time.monotonic_ns())
        return (plant - self.get_clock().now().nanoseconds) * 1e-9

    def _on_sync(self, data: bytes) -> None:
        """``joint_states``: the newest sample's stamp, sent when it was due (plant clock)."""
        rx = time.monotonic_ns()
        try:
            stamp = cdr.header_stamp_cdr(data, contract.JOINT_STATES.name)
        except contract.ContractError:
            return
        self.plant_clock.observe(stamp, rx)

    def _on_clock(self, msg: Any) -> None:
        self._set_clock(msg)
        j = self._first_or(contract.time_to_ns(msg.clock) // self.dt_ns)
        if self.last_j < 0 or j == self.last_j or j >= self.last_j + self.stride:
            self.publish_from(j)

    def _first_or(self, j: int) -> int:
        """The first preview starts at sample 0 (the controller reports x1d for every sample
        it observed, the first message's included; the clock is already at that message's
        newest sample), unless the clock is past half the preview."""
        return 0 if self.last_j < 0 and j < self.preview // 2 else j

    def publish_from(self, j: int) -> None:
        """Publish the preview whose first point is sample ``j``."""
        sample, dt = self.reference.sample, self.dt
        values: list[float] = []
        for i in range(self.preview):
            values += sample((j + i) * dt)
        self.pub.publish(self._writer.pack((self.epoch_ns or 0) + j * self.dt_ns, values,
                                           self._offsets))
        self.published += 1
        self.last_j = j


def main(args: list[str] | None = None) -> int:
    return run_node(lambda args: ReferenceNode(args=args), args, 'eha_reference')


if __name__ == '__main__':
    sys.exit(main())
