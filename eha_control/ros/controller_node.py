"""``eha_controller`` node: ``eha_control.core.controller.Controller`` on the topic contract.

On each ``joint_states`` sample (stamp t_k) it calls ``Controller.step(t, y1, y2, y3, ref)``
with ``y3 = pressure_from_force(model A, effort)`` and ``ref`` = the reference at
``ref_time(t)``, and at once publishes ``valve_command`` (stamped t_k) and ``controller_state``.

The reference comes as ``JointTrajectory`` previews.  When the needed time is one of the
received points it is used as is (lockstep: bit-exact with ``offline.simulate``); otherwise
the latest point at or before it is extrapolated with its derivatives (Taylor, third order).
If no point at or before the needed time has arrived yet:

* lockstep (``use_sim_time: true``): the sample waits until it has (deterministic runs);
* realtime: the sample waits until the next state arrives, then it is dropped (counted,
  warned); a needed time earlier than every received point uses the earliest point.

A state re-published with the stamp of the last processed sample (the sim's start-up
handshake) gets the same command again; the controller is not stepped twice.

Input checks (issue 5): every message goes through the contract's readers (joint, lengths,
finite values) and, in realtime, a stamp check against the node clock — a ``joint_states``
sample older than ``state_timeout`` or more than ``max_future`` ahead, a ``reference`` more
than 1 s away, is rejected, counted (``/diagnostics``: ``rejected_*``) and logged (throttled),
never used.  No valid state for ``state_timeout`` (steady clock): the controller reports the
state as lost (warning, WARN diagnostic) — it commands nothing without a fresh state, and the
plant's watchdog holds the valve at its safe current.  When states come back it resumes
cleanly: the command history of the delay compensation is reset to the 0 A the plant applied.
"""

from __future__ import annotations

import bisect
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from eha_control import params as P
from eha_control.core.controller import Controller
from eha_control.params.node_local import CONTROLLER_EXTRAS
from eha_control.ros.parameters import declare_extras, declare_schema, guard_live_changes
from eha_control.ros.runtime import Throttle, diagnostic_array, run_node, take_clock
from eha_msgs_py import cdr
from eha_msgs_py import contract as C

__all__ = ['ControllerNode', 'ReferenceBuffer', 'main']

SECTION = 'eha_controller'
EXTRAS = CONTROLLER_EXTRAS  #: node-local parameters (eha_control.params.node_local)
_REF_WINDOW_NS = 1_000_000_000  #: realtime: a reference stamp further away is rejected
RefSample = tuple[float, float, float, float]


class ReferenceBuffer:
    """Reference points by time [ns]: exact look-up, else Taylor from the latest earlier one."""

    def __init__(self, keep_ns: int) -> None:
        self.keep_ns = keep_ns
        self.points: dict[int, RefSample] = {}
        self.times: list[int] = []  #: sorted

    def add(self, samples: list[tuple[int, RefSample]]) -> None:
        pts, times = self.points, self.times
        for t, vals in samples:
            if t not in pts:
                if times and t < times[-1]:
                    bisect.insort(times, t)
                else:
                    times.append(t)
            pts[t] = vals

    def prune(self, before_ns: int) -> None:
        """Forget points older than ``before_ns - keep_ns`` (keeping the latest such one) and,
        whatever the states do, points more than ``2 keep_ns`` older than the newest point."""
        times = self.times
        if not times:
            return
        cut = max(before_ns, times[-1] - self.keep_ns) - self.keep_ns
        i = bisect.bisect_left(times, cut)
        if i > 1:
            for t in times[:i - 1]:
                del self.points[t]
            del times[:i - 1]

    def at(self, t_ns: int, extrapolate: bool) -> RefSample | None:
        """Reference at ``t_ns``: exact point, else Taylor from the latest point before it.

        None when there is no point at or before ``t_ns`` or (``extrapolate`` false) when the
        needed time is beyond the newest point.
        """
        exact = self.points.get(t_ns)
        if exact is not None:
            return exact
        times = self.times
        if not times:
            return None
        if t_ns > times[-1] and not extrapolate:
            return None
        i = bisect.bisect_right(times, t_ns) - 1
        if i < 0:
            return None
        t0 = times[i]
        r0, r1, r2, r3 = self.points[t0]
        h = (t_ns - t0) * 1e-9
        return (r0 + h * (r1 + h * (r2 / 2.0 + h * r3 / 6.0)),
                r1 + h * (r2 + h * r3 / 2.0),
                r2 + h * r3,
                r3)

    def earliest(self) -> RefSample | None:
        return self.points[self.times[0]] if self.times else None


class ControllerNode(Node):
    def __init__(self, args: Sequence[str] | None = None, **kwargs: Any) -> None:
        super().__init__('eha_controller', **kwargs)
        self.values = declare_schema(self, SECTION, args, EXTRAS)
        self.throttle = Throttle(1.0)
        self.extra = declare_extras(self, EXTRAS, args)
        self.state_timeout_ns = int(self.extra['state_timeout'] * 1e9)
        self.max_future_ns = int(self.extra['max_future'] * 1e9)
        self.rejected: dict[str, int] = {}
        self.state_lost = False
        self.state_losses = 0
        self.saturated = 0
        self._rx_ns: int | None = None  #: steady time of the last valid state
        self._step_ns_max = 0
        self._step_ns_sum = 0
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.exit_code = 0
        self._build()
        guard_live_changes(self, SECTION, self._apply)
        self.joint = self.values['joint_name']
        self.refs = ReferenceBuffer(keep_ns=max(1_000_000_000, 50 * self.dt_ns))
        self.pending: deque[tuple[int, float, float, float]] = deque()
        self.last_stamp: int | None = None
        self.origin_ns: int | None = 0 if self.lockstep else None
        self.dropped = 0
        self.processed = 0
        self.pub_cmd = self.create_publisher(C.VALVE_COMMAND.type, C.VALVE_COMMAND.name,
                                             C.VALVE_COMMAND.writer_qos())
        self.pub_state = self.create_publisher(C.CONTROLLER_STATE.type, C.CONTROLLER_STATE.name,
                                               C.CONTROLLER_STATE.writer_qos())
        # raw subscriptions read by the contract's CDR readers: a 20-point preview costs
        # ~35 us that way instead of ~150 us as a Python message (same checks either way)
        self.sub_ref = self.create_subscription(C.REFERENCE.type, C.REFERENCE.name,
                                                self._on_reference, C.REFERENCE.qos(),
                                                raw=True)
        self.sub_state = self.create_subscription(C.JOINT_STATES.type, C.JOINT_STATES.name,
                                                  self._on_state, C.JOINT_STATES.qos(),
                                                  raw=True)
        self._set_clock = None
        if self.lockstep:
            self._clock_from_states()
        self.failures = 0
        self.pub_diag = self.create_publisher(C.DIAGNOSTICS.type, C.DIAGNOSTICS.name,
                                              C.DIAGNOSTICS.qos())
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._stale_timer = (None if self.lockstep else self.create_timer(
            0.01, self._check_states, clock=Clock(clock_type=ClockType.STEADY_TIME)))
        # the 1 kHz publications go out as bytes from precompiled CDR writers
        self._cmd_w = cdr.CommandWriter(self.joint)
        self._sig_w = cdr.SignalsWriter(C.CONTROLLER_SIGNALS)
        self._cmd_data: bytes | None = None  #: the last valve_command sent (re-sent as is)
        self._wait_subs = int(self.extra['wait_for_subscribers'])
        self._u_sent: float | None = None
        cfg = self.ctrl.cfg
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "realtime"}: design {cfg.design}, observer '
            f'{"on" if cfg.observer else "off"}, delay_comp {cfg.delay_comp}, reference lead '
            f'{self.lead_ns * 1e-6:g} ms')

    def _clock_from_states(self) -> None:
        """Lockstep: the sim stamps each sample with the /clock tick it publishes right after
        it, so the node clock is set from the state stamps instead of a /clock reader of its
        own (one reader less per tick on the loop's critical path; rclpy 7.1.6 has no public
        switch for the time source's subscription)."""
        self._set_clock = take_clock(self)
        self._clock_msg = C.Clock()

    def _publish_diagnostics(self) -> None:
        n = self.processed
        values = {'samples': n, 'dropped_no_reference': self.dropped,
                  'step_failures': self.failures, 'waiting': len(self.pending),
                  'last_stamp_ns': self.last_stamp, 'state_lost': self.state_lost,
                  'state_losses': self.state_losses, 'saturated': self.saturated,
                  'mL_hat_N': self.ctrl.mL_hat, 'u_A': self._u_sent,
                  'step_time_mean_s': self._step_ns_sum / n * 1e-9 if n else None,
                  'step_time_max_s': self._step_ns_max * 1e-9,
                  'rejected_total': sum(self.rejected.values())}
        values.update({f'rejected_{k}': v for k, v in sorted(self.rejected.items())})
        message = ('joint_states lost: not commanding' if self.state_lost else
                   'running' if self.processed else 'waiting for joint_states')
        self.pub_diag.publish(diagnostic_array(
            self, message, values, ok=not (self.dropped or self.failures or self.state_lost)))

    # -- input checks -------------------------------------------------------------------
    def _reject(self, what: str, reason: str, exc: Exception) -> None:
        key = f'{what}_{reason}'
        self.rejected[key] = self.rejected.get(key, 0) + 1
        if self.throttle(f'rej_{what}'):
            self.get_logger().warning(
                f'rejected {what} ({reason}; {self.rejected[key]} so far): {exc}')

    def _check_states(self) -> None:
        """Realtime, steady clock: no valid state for ``state_timeout`` -> report it lost."""
        if self._rx_ns is None or self.state_lost:
            return
        gap = time.monotonic_ns() - self._rx_ns
        if gap > self.state_timeout_ns:
            self.state_lost = True
            self.state_losses += 1
            self.get_logger().warning(
                f'no valid joint_states for {gap * 1e-6:.1f} ms (> state_timeout): not '
                'commanding; the plant holds its safe current')
            self._publish_diagnostics()

    def _build(self) -> None:
        cfg = P.controller_config(self.values)
        self.ctrl = Controller(cfg)
        self.dt_ns = round(1e9 / cfg.rate_hz)
        self.lead_ns = round(self.ctrl.ref_time(0.0) * 1e9)
        self.area = cfg.model.A
        self.d = cfg.model.d

    def _apply(self, changed: dict[str, Any]) -> None:
        """Live change: new law/gains, keeping the observer state and the last current."""
        old = self.ctrl
        self.values.update(changed)
        self._build()
        self.ctrl.carry_over(old)
        self.get_logger().info(f'parameters changed: {changed}')

    # -- inputs -------------------------------------------------------------------------
    def _on_reference(self, data: bytes) -> None:
        try:
            samples = cdr.read_reference_cdr(data, self.joint)
            if not self.lockstep and samples:
                C.check_stamp(samples[0][0], self.get_clock().now().nanoseconds, 'reference',
                              max_age_ns=_REF_WINDOW_NS, future_ns=_REF_WINDOW_NS)
        except C.ContractError as exc:
            self._reject('reference', 'stamp' if 'stamp' in str(exc) else 'malformed', exc)
            return
        except Exception as exc:  # noqa: BLE001 - a message the CDR reader cannot parse
            self._reject('reference', 'malformed', exc)
            return
        self.refs.add(samples)
        if self.pending:
            self._process()
        else:
            self.refs.prune(self.last_stamp if self.last_stamp is not None else 0)

    def _on_state(self, data: bytes) -> None:
        if self._wait_subs:  # start-up: the observers of controller_state first
            if self.pub_state.get_subscription_count() < self._wait_subs:
                if self.throttle('t6'):
                    self.get_logger().info(
                        f'waiting for {self._wait_subs} controller_state subscriptions '
                        f'({self.pub_state.get_subscription_count()} so far)')
                return
            self._wait_subs = 0
        try:
            stamp, y1, y2, force = cdr.read_state_cdr(data, self.joint)
            if not self.lockstep:
                C.check_stamp(stamp, self.get_clock().now().nanoseconds, 'joint_states',
                              max_age_ns=self.state_timeout_ns, future_ns=self.max_future_ns)
        except C.ContractError as exc:
            text = str(exc)
            reason = ('future' if 'future' in text else 'stale' if 'old' in text
                      else 'malformed')
            self._reject('joint_states', reason, exc)
            return
        except Exception as exc:  # noqa: BLE001 - a message the CDR reader cannot parse
            self._reject('joint_states', 'malformed', exc)
            return
        if not self.lockstep:
            now = time.monotonic_ns()
            if self.state_lost:
                self.state_lost = False
                self.ctrl.assume_applied(0.0)  # the plant's watchdog held 0 A meanwhile
                self.get_logger().info(
                    f'joint_states resumed after {(now - (self._rx_ns or now)) * 1e-6:.1f} '
                    'ms: commanding again (command history reset to 0 A)')
            self._rx_ns = now
        last = self.pending[-1][0] if self.pending else self.last_stamp
        if last is not None and stamp <= last:
            if stamp == self.last_stamp and not self.pending and self._cmd_data is not None:
                self.pub_cmd.publish(self._cmd_data)  # re-published sample: same answer
            return
        if self._set_clock is not None:
            self._clock_msg.clock = C.ns_to_time(stamp)
            self._set_clock(self._clock_msg)
        if self.origin_ns is None:
            self.origin_ns = stamp
        self.pending.append((stamp, y1, y2, force))
        self._process()

    # -- the step -----------------------------------------------------------------------
    def _process(self) -> None:
        refs = self.refs
        while self.pending:
            stamp, y1, y2, force = self.pending[0]
            need = stamp + self.lead_ns
            ref = refs.at(need, extrapolate=not self.lockstep)
            if ref is None and not self.lockstep:
                early = refs.earliest()
                if early is not None and need < refs.times[0]:
                    ref = early
            if ref is None:
                if self.lockstep or len(self.pending) == 1:
                    if self.throttle('t3'):
                        self.get_logger().info(
                            f'waiting for the reference at {need * 1e-9:.4f} s')
                    return
                self.pending.popleft()
                self.dropped += 1
                if self.throttle('t4'):
                    self.get_logger().warning(
                        f'no reference for the sample at {stamp * 1e-9:.4f} s: no command '
                        f'({self.dropped} dropped)')
                continue
            self.pending.popleft()
            self._step(stamp, y1, y2, force, ref)
        refs.prune(self.last_stamp if self.last_stamp is not None else 0)

    def _step(self, stamp: int, y1: float, y2: float, force: float, ref: RefSample) -> None:
        k, rem = divmod(stamp - (self.origin_ns or 0), self.dt_ns)
        t = k * self.ctrl.dt if rem == 0 else (stamp - (self.origin_ns or 0)) * 1e-9
        y3 = C.pressure_from_force(self.area, force)
        t0 = time.monotonic_ns()
        try:
            u = self.ctrl.step(t, y1, y2, y3, ref)
            if not math.isfinite(u):
                raise ArithmeticError(f'non-finite current {u!r}')
        except (ArithmeticError, ValueError) as exc:  # a diverged state (inf, nan)
            u = 0.0
            self.failures += 1
            if self.throttle('t5'):
                self.get_logger().error(f'controller step failed at {stamp * 1e-9:.4f} s '
                                        f'({exc!r}): sending 0 A')
        dt = time.monotonic_ns() - t0
        self._step_ns_sum += dt
        if dt > self._step_ns_max:
            self._step_ns_max = dt
        if abs(u) >= self.ctrl.cfg.i_max:
            self.saturated += 1
        data = self._cmd_data = self._cmd_w.pack(stamp, u)
        self.pub_cmd.publish(data)
        self._u_sent = u
        self.last_stamp = stamp
        self.processed += 1
        here = self.refs.at(stamp, extrapolate=True) if self.lead_ns else ref
        x1d = here[0] if here is not None else ref[0]
        mL_hat = self.ctrl.mL_hat
        self.pub_state.publish(self._sig_w.pack(
            stamp, (y1 - x1d, x1d, mL_hat, mL_hat * math.sin(self.d * y1),
                    self.ctrl.x3_star, u)))


def main(args: list[str] | None = None) -> int:
    return run_node(lambda args: ControllerNode(args=args), args, 'eha_controller')


if __name__ == '__main__':
    sys.exit(main())
