"""``eha_controller`` node: ``eha_control.core.controller.Controller`` on the topic contract.

A thin wrapper over ``eha_control.core.controller_loop.ControllerLoop``: each
``joint_state_series`` message (raw CDR) goes to the loop, which observes every sample and
plans a horizon after the newest; the node publishes the ``valve_command`` (the horizon,
stamped with the newest sample it answers, ``frame_id`` = this controller's session) and the
message's ``controller_state`` rows.  ``reference`` previews feed the loop's reference
buffer.  See ``controller_loop`` for the reference wait/drop rule and the handshake repeat.

Input checks: every message goes through the contract's CDR readers (joint, lengths, finite
values); in realtime a stamp further than ``clock_tolerance`` from this node's clock is
refused (two hosts whose clocks disagree that much are misconfigured; nothing else compares
another host's stamps with this clock).  Rejected messages are counted (``/diagnostics``:
``rejected_*``) and logged (throttled), never used.  No valid message for ``state_timeout``
(this host's steady clock) is a lost state (warning, WARN diagnostic): the controller
commands nothing without fresh samples and the plant's watchdog holds its safe current; when
samples come back the plan restarts from the 0 A the plant applied.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from eha_control import params
from eha_control.core.baselines import make_controller
from eha_control.core.controller_loop import Command, ControllerLoop
from eha_control.params.node_local import CONTROLLER_EXTRAS
from eha_control.ros.parameters import declare_extras, declare_schema, guard_live_changes
from eha_control.ros.runtime import (Throttle, diagnostic_array, run_node, take_clock,
                                     writer_known)
from eha_msgs_py import cdr
from eha_msgs_py import contract

__all__ = ['ControllerNode', 'main']

SECTION = 'eha_controller'
EXTRAS = CONTROLLER_EXTRAS  #: node-local parameters (eha_control.params.node_local)


#: the controller's joint_state_series history: 100 messages, 0.1 s at one sample per
#: message, so a busy moment (start-up) loses no sample the estimators must see (at the
#: contract's depth of 10, M = 1 lost 4-15 samples in the first 60 ms of every run)
_SERIES_DEPTH = 100

#: realtime: the waiting controller_state rows go out once joint_state_series has been quiet
#: this long (the run's end, or a stall: the observers are not kept waiting) [ns]
_STATE_FLUSH_NS = 15_000_000


class ControllerNode(Node):
    """The controller on the contract (see the module doc)."""

    def __init__(self, args: Sequence[str] | None = None, **kwargs: Any) -> None:
        super().__init__('eha_controller', **kwargs)
        self.values = declare_schema(self, SECTION, args, EXTRAS)
        self.extra = declare_extras(self, EXTRAS, args)
        self.throttle = Throttle(1.0)
        self.state_timeout_ns = int(self.extra['state_timeout'] * 1e9)
        self.tolerance_ns = int(self.extra['clock_tolerance'] * 1e9)
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.exit_code = 0
        self.joint = self.values['joint_name']
        #: this controller's session: the plant accepts one commander at a time
        self.session = f'{self.get_name()}-{os.getpid()}-{time.monotonic_ns() % 10**9}'
        self._build()
        guard_live_changes(self, SECTION, self._apply)
        self.rejected: dict[str, int] = {}
        self.state_lost = False
        self.state_losses = 0
        self._rx_ns: int | None = None  #: steady time of the last valid message
        self._plan_ns_sum = 0
        self._plan_ns_max = 0
        # one message per joint_state_series message: at most the sample rate (M = 1)
        per_s = 1e9 / self.dt_ns
        self.pub_cmd = self.create_publisher(contract.VALVE_COMMAND.type,
                                             contract.VALVE_COMMAND.name,
                                             contract.VALVE_COMMAND.writer_qos(per_s))
        self.pub_state = self.create_publisher(contract.CONTROLLER_STATE.type,
                                               contract.CONTROLLER_STATE.name,
                                               contract.CONTROLLER_STATE.writer_qos(per_s))
        self.sub_ref = self.create_subscription(
            contract.REFERENCE.type, contract.REFERENCE.name, self._on_reference,
            contract.REFERENCE.qos(), raw=True)
        self.sub_state: Any = None
        self._set_clock = None
        if self.lockstep:  # the node clock follows the sample stamps (no /clock reader)
            self._set_clock = take_clock(self)
            self._clock_msg = contract.Clock()
        self.pub_diag = self.create_publisher(contract.DIAGNOSTICS.type,
                                              contract.DIAGNOSTICS.name,
                                              contract.DIAGNOSTICS.qos())
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self._stale_timer = (None if self.lockstep else
                             self.create_timer(0.01, self._check_states, clock=steady))
        self._cmd_w = cdr.HorizonWriter(self.joint, self.session)
        self._sig_w = cdr.SignalSeriesWriter(contract.CONTROLLER_SIGNALS)
        #: samples per controller_state message (0: one per loop message; lockstep always)
        self._obs_samples = 0 if self.lockstep else int(self.extra['observation_samples'])
        self._state_rows: list[Any] = []  #: controller_state rows waiting for their message
        self._wait_subs = int(self.extra['wait_for_subscribers'])
        #: start-up handshake (wait_for_readers >= 0): joint_state_series is subscribed only
        #: once valve_command and controller_state have their readers (the plant waits for
        #: this subscription); -1: at once
        self._handshake = int(self.extra['wait_for_readers'])
        self._t0 = time.monotonic()
        self._ready_timer = None
        if self._handshake < 0:
            self._subscribe_state()
        else:
            self._ready_timer = self.create_timer(0.01, self._check_ready, clock=steady)
        cfg = self.ctrl.cfg
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "realtime"}: design {cfg.design}, observer '
            f'{"on" if cfg.observer else "off"}, delay_comp {cfg.delay_comp}, horizon '
            f'{self.horizon}, reference lead {cfg.lead_s * 1e3:g} ms, session {self.session}')

    def _subscribe_state(self) -> None:
        self.sub_state = self.create_subscription(
            contract.JOINT_STATE_SERIES.type, contract.JOINT_STATE_SERIES.name, self._on_series,
            contract.JOINT_STATE_SERIES.qos(_SERIES_DEPTH), raw=True)

    def _check_ready(self) -> None:
        if self._ready_timer is None or self._ready_timer.is_canceled():
            return
        cmd, state = self.pub_cmd.get_subscription_count(), self.pub_state.get_subscription_count()
        if cmd < 1 + self._handshake or state < self._wait_subs:
            return
        # and this side knows the writers it reads: a reader that has not matched a writer
        # yet drops its messages, so a first preview or a first sample sent before the match
        # comes only when discovery catches up (50-150 ms of a run without commands, in
        # fresh-clone CI runs): the reference's writer matched, the plant's series writer
        # discovered (the graph holds it, so the subscription matches it when created)
        if (self.sub_ref.get_publisher_count() < 1
                or not writer_known(self, contract.JOINT_STATE_SERIES.name)):
            return
        self._ready_timer.cancel()  # (not destroyed inside its own callback)
        self._wait_subs = 0  # matched: nothing to wait for in _on_series
        self._subscribe_state()
        self.get_logger().info(
            f'start-up: valve_command has {cmd} readers, controller_state {state}, '
            f'{time.monotonic() - self._t0:.2f} s after start: subscribed to '
            f'{contract.JOINT_STATE_SERIES.name}')

    def _build(self) -> None:
        v = self.values
        self.ctrl = make_controller(v)
        self.horizon = int(v['horizon'])
        self.dt_ns = round(1e9 / v['rate_hz'])
        self.loop = ControllerLoop(self.ctrl, dt_ns=self.dt_ns, horizon=self.horizon,
                                   lockstep=self.lockstep,
                                   area=params.controller_config(v).model.A)

    def _apply(self, changed: dict[str, Any]) -> None:
        """Live change: a new law and gains; the estimates, the plan and the buffers carry on."""
        old_loop = self.loop
        self.values.update(changed)
        self._build()
        self.ctrl.carry_over(old_loop.ctrl)
        self.loop.refs, self.loop.origin_ns = old_loop.refs, old_loop.origin_ns
        self.loop.last_answered = old_loop.last_answered
        self.get_logger().info(f'parameters changed: {changed}')

    def _publish_diagnostics(self) -> None:
        loop = self.loop
        n = loop.processed
        values = {'messages': n, 'samples': loop.samples, 'dropped_no_reference': loop.dropped,
                  'plan_failures': loop.failures, 'waiting': len(loop.waiting),
                  'last_answered_ns': loop.last_answered, 'state_lost': self.state_lost,
                  'state_losses': self.state_losses, 'saturated': loop.saturated,
                  'mL_hat_N': self.ctrl.mL_hat, 'session': self.session,
                  'plan_time_mean_s': self._plan_ns_sum / n * 1e-9 if n else None,
                  'plan_time_max_s': self._plan_ns_max * 1e-9,
                  'rejected_total': sum(self.rejected.values())}
        values.update({f'rejected_{k}': v for k, v in sorted(self.rejected.items())})
        message = ('joint_state_series lost: not commanding' if self.state_lost else
                   'running' if n else 'waiting for joint_state_series')
        self.pub_diag.publish(diagnostic_array(
            self, message, values, ok=not (loop.dropped or loop.failures or self.state_lost)))

    # -- input checks -------------------------------------------------------------------
    def _reject(self, what: str, reason: str, exc: Exception) -> None:
        key = f'{what}_{reason}'
        self.rejected[key] = self.rejected.get(key, 0) + 1
        if self.throttle(f'reject_{what}'):
            self.get_logger().warning(
                f'rejected {what} ({reason}; {self.rejected[key]} so far): {exc}')

    def _check_clock(self, stamp: int, what: str) -> None:
        if not self.lockstep:
            contract.check_stamp(stamp, self.get_clock().now().nanoseconds, what,
                                 max_age_ns=self.tolerance_ns, future_ns=self.tolerance_ns)

    def _check_states(self) -> None:
        """Realtime, steady clock: no valid message for ``state_timeout`` -> report it lost;
        the controller_state rows waiting go out once the series pause (a run's end)."""
        if self._rx_ns is None:
            return
        gap = time.monotonic_ns() - self._rx_ns
        if self._state_rows and gap > _STATE_FLUSH_NS:
            self._publish_state()
        if self.state_lost:
            return
        if gap > self.state_timeout_ns:
            self.state_lost = True
            self.state_losses += 1
            self.get_logger().warning(
                f'no valid joint_state_series for {gap * 1e-6:.1f} ms (> state_timeout): not '
                'commanding; the plant holds its safe current')
            self._publish_diagnostics()

    # -- inputs -------------------------------------------------------------------------
    def _on_reference(self, data: bytes) -> None:
        try:
            points = cdr.read_reference_cdr(data, self.joint)
            if points:
                self._check_clock(points[0][0], 'reference')
        except contract.ContractError as exc:
            self._reject('reference', 'stamp' if 'stamp' in str(exc) else 'malformed', exc)
            return
        except Exception as exc:  # noqa: BLE001 - a message the CDR reader cannot parse
            self._reject('reference', 'malformed', exc)
            return
        self._send(self.loop.reference(points))

    def _on_series(self, data: bytes) -> None:
        if self._wait_subs:  # start-up: the observers of controller_state first
            if self.pub_state.get_subscription_count() < self._wait_subs:
                if self.throttle('wait_subscribers'):
                    self.get_logger().info(
                        f'waiting for {self._wait_subs} controller_state subscriptions '
                        f'({self.pub_state.get_subscription_count()} so far)')
                return
            self._wait_subs = 0
        try:
            samples = cdr.read_state_series_cdr(data, self.joint)
            self._check_clock(samples[-1][0], contract.JOINT_STATE_SERIES.name)
        except contract.ContractError as exc:
            text = str(exc)
            reason = ('future' if 'future' in text else 'stale' if 'old' in text
                      else 'malformed')
            self._reject('joint_state_series', reason, exc)
            return
        except Exception as exc:  # noqa: BLE001 - a message the CDR reader cannot parse
            self._reject('joint_state_series', 'malformed', exc)
            return
        if not self.lockstep:
            now = time.monotonic_ns()
            if self.state_lost:
                self.state_lost = False
                self.loop.restart()
                self.get_logger().info(
                    f'joint_state_series resumed after {(now - (self._rx_ns or now)) * 1e-6:.1f}'
                    ' ms: commanding again (plan restarted from 0 A)')
            self._rx_ns = now
        elif self._set_clock is not None:
            self._clock_msg.clock = contract.ns_to_time(samples[-1][0])
            self._set_clock(self._clock_msg)
        t0 = time.monotonic_ns()
        commands = self.loop.message(samples)
        dt = time.monotonic_ns() - t0
        self._plan_ns_sum += dt
        self._plan_ns_max = max(self._plan_ns_max, dt)
        self._send(commands)

    def _send(self, commands: list[Command]) -> None:
        for c in commands:
            if c.currents:
                self.pub_cmd.publish(self._cmd_w.pack(
                    c.answered_ns, [u for _t, u in c.currents],
                    [t - c.answered_ns for t, _u in c.currents]))
            if c.repeat or not c.state_rows:
                continue
            if not self._obs_samples:
                self._publish_state(c.state_rows)
                continue
            self._state_rows += c.state_rows
            if len(self._state_rows) >= self._obs_samples:
                self._publish_state()
        if commands and self.throttle('waiting') and self.loop.waiting:
            self.get_logger().info(f'{len(self.loop.waiting)} messages wait for the reference: '
                                   f'{self._reference_held()}')

    def _reference_held(self) -> str:
        """What the loop holds of the reference against what its oldest waiting message
        needs, and how many reference writers this reader matched (0: discovery)."""
        loop, times = self.loop, self.loop.refs.times
        need = loop.first_needed(loop.waiting[0][-1][0])
        held = ('no points' if not times else
                f'points from {(times[0] - need) * 1e-6:+.1f} to {(times[-1] - need) * 1e-6:+.1f}'
                ' ms of the first one it needs')
        return f'{held}; {self.sub_ref.get_publisher_count()} reference writers matched'


    def _publish_state(self, rows: list[Any] | None = None) -> None:
        """One ``controller_state`` message of ``rows`` (None: those waiting)."""
        if rows is None:
            rows, self._state_rows = self._state_rows, []
        if not rows:
            return
        stamp = rows[0][0]
        values: list[float] = []
        for row in rows:
            values += row[1:]
        self.pub_state.publish(self._sig_w.pack(stamp, values, [row[0] - stamp for row in rows]))

    def close(self) -> None:
        """At exit: the controller_state rows still waiting."""
        try:
            self._publish_state()
        except Exception as exc:  # noqa: BLE001 - at exit (context gone): report, go on
            self.get_logger().warning(f'last controller_state message not sent: {exc!r}')


def main(args: list[str] | None = None) -> int:
    """The ``eha_controller_node`` console script."""
    return run_node(lambda args: ControllerNode(args=args), args, 'eha_controller')


if __name__ == '__main__':
    sys.exit(main())
