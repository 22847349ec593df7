"""``eha_sim`` node: the simulated EHA on the topic contract (``eha_msgs_py.contract``).

``PlantNode`` is the plant side shared by the sim and every hardware driver: it runs the
sample clock, publishes ``joint_states`` and ``applied_current`` (the current actually written,
after limits and watchdog), validates every ``valve_command`` (malformed, off-grid, future or
stale stamps are rejected and counted, never applied), latches ``estop`` until the
``estop_reset`` service, and passes every command through ``eha_sim.safety.SafetyLayer``
(watchdog on the steady clock, current saturation, position soft limits, velocity limit)
before the driver (``eha_sim.driver.Driver``) writes it.  A ``DriverError`` puts it in the safe
state (0 A, an error log line, an ERROR on ``/diagnostics``) and it keeps trying; it never
exits for a device fault.  ``SimNode`` is ``PlantNode`` over ``SimDriver`` (the model below);
``eha_sim.ros.driver_node.DriverNode`` is the same node over a UDP actuator.

The sim is a thin wrapper over ``eha_sim.plant.Plant``.  Sample k (state at t_k = epoch + k dt) is
published on ``joint_states`` (and the noise-free ``sim/ground_truth``) at t_k; the command the
controller computes from it (``valve_command`` stamped t_k) is applied over [t_{k+d}, t_{k+d+1})
(zero-order hold, d = ``command_delay`` samples of delay, default 1) — exactly
``eha_control.analysis.offline.simulate(..., delay=d)``.  d is the command's deadline in sample periods:
at 1 kHz over DDS a one-period deadline is missed whenever the round trip takes more than
1 ms; ``command_delay: 2`` with the controller's ``delay_comp: 2`` doubles it for the same
tracking (``eha sim --delay 2``).

Modes (``use_sim_time``):

* realtime (``use_sim_time: false``): a wall-clock timer at ``rate_hz``.  At tick k the sim
  publishes the precomputed sample k, latches the command for sample k-d (if it is not there
  it is a *lost command* and the newest command received so far for an earlier sample is
  held), integrates over [t_k, t_{k+1}) and measures sample k+1.  A tick that comes late by
  whole periods integrates through the missed samples without publishing them
  (``missed_samples``; a sample never published has no command to lose).
* lockstep (``use_sim_time: true``): the sim owns ``/clock`` (one tick per sample) and
  advances over [t_k, t_{k+1}) only once the command for sample k-d has arrived, so a run is
  deterministic and goes as fast as the middleware allows.  Start-up handshake: sample 0
  (and its ``/clock``) is re-published every 0.1 s until its command comes back, so late
  discovery cannot lose the first messages.

Node-local parameters (besides the schema's ``eha_sim`` section): ``duration`` [s] (stop after
``round(duration * rate) + 1`` samples, as ``offline.simulate``; 0 = until shut down),
``summary_file`` (JSON written when the run ends and at exit: rate, lost commands, RTT
percentiles), ``wait_for_subscribers`` (``sim/ground_truth`` subscriptions to wait for before
sample 0, e.g. a monitor or recorder), and the safety layer's (``SAFETY_EXTRAS``:
``command_timeout``, ``safe_current``, ``position_min``/``position_max``, ``velocity_limit``,
``max_command_age``, ``fault_holdoff``; see the README, "Bring up your own actuator").  Loop statistics and the
safety counters also go to ``/diagnostics`` at 1 Hz (and at once on a fault or an e-stop).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from array import array
from collections.abc import Sequence
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from eha_sim.config import plant_config
from eha_control.params.node_local import PLANT_EXTRAS, SAFETY_EXTRAS
from eha_control.params.node_local import Extra
from eha_control.ros.parameters import (ConfigError, declare_extras, declare_schema,
                                        guard_live_changes)
from eha_control.ros.runtime import Throttle, diagnostic_array, run_node, take_clock
from eha_msgs_py import cdr
from eha_msgs_py import contract as C
from eha_sim.driver import Driver, DriverError, Reading, SimDriver
from eha_sim.safety import SafetyConfig, SafetyLayer

__all__ = ['EXTRAS', 'PlantNode', 'RttHistogram', 'SAFETY_EXTRAS', 'SimNode', 'main']

SECTION = 'eha_sim'
#: the node-local parameters of every plant node (run length, safety layer, scheduling;
#: defined in eha_control.params.node_local, where eha run and the params checks read them too)
EXTRAS = PLANT_EXTRAS
_HANDSHAKE_PERIOD_S = 0.1
_SETTLE_S = 0.3  #: realtime: let the other endpoint pairs match after ours did


class RttHistogram:
    """Round-trip times in 1 us bins up to 100 ms (plus overflow): O(1) memory, percentiles."""

    BIN_NS = 1000
    BINS = 100_000

    def __init__(self) -> None:
        self.counts = array('q', bytes(8 * (self.BINS + 1)))
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        i = ns // self.BIN_NS
        self.counts[i if i < self.BINS else self.BINS] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile(self, q: float) -> float | None:
        """q-quantile [s] (upper edge of its bin), None without samples."""
        if self.n == 0:
            return None
        import numpy as np

        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        i = int(np.searchsorted(cum, q * self.n))
        if i >= self.BINS:  # the overflow bin: all we know is the maximum
            return self.max_ns * 1e-9
        return min((i + 1) * self.BIN_NS, self.max_ns) * 1e-9


class PlantNode(Node):
    """The plant side on the contract around one ``Driver`` (see the module doc)."""

    kind = 'plant'  #: for the start-up log line

    def make_driver(self, values: dict[str, Any]) -> Driver:  # pragma: no cover - abstract
        raise NotImplementedError

    def __init__(self, args: Sequence[str] | None = None, node_name: str = 'eha_sim',
                 extras: Sequence[Extra] = EXTRAS, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.values = declare_schema(self, SECTION, args, extras)
        self.throttle = Throttle(1.0)
        self.extra = declare_extras(self, extras, args)
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.finished = False
        self.exit_code = 0
        v = self.values
        self.joint = v['joint_name']
        self.cfg = plant_config(v)
        self.area = self.cfg.params.A
        self.driver = self.make_driver(v)
        if self.lockstep and not getattr(self.driver, 'supports_lockstep', False):
            msg = (f'use_sim_time: true (lockstep) needs a driver that waits for every '
                   f'command; {type(self.driver).__name__} runs in real time only')
            raise ConfigError(msg)
        x = self.extra
        if abs(x['safe_current']) > v['i_max']:
            msg = (f'{node_name}.safe_current = {x["safe_current"]!r} is not allowed: '
                   f'|safe_current| must not exceed i_max = {v["i_max"]!r}')
            raise ConfigError(msg)
        if x['position_min'] >= x['position_max']:
            msg = (f'{node_name}.position_min = {x["position_min"]!r} must be below '
                   f'position_max = {x["position_max"]!r}')
            raise ConfigError(msg)
        self.safety = SafetyLayer(SafetyConfig(
            i_max=v['i_max'], command_timeout_s=x['command_timeout'],
            safe_current=x['safe_current'], position_min=x['position_min'],
            position_max=x['position_max'], velocity_limit=x['velocity_limit'],
            fault_holdoff_s=x['fault_holdoff'], watchdog=not self.lockstep))
        self.dt_ns = round(1e9 / v['rate_hz'])
        self.dt_s = 1.0 / v['rate_hz']
        self.max_age_samples = max(1, round(x['max_command_age'] * 1e9 / self.dt_ns))
        self.max_age_ns = self.max_age_samples * self.dt_ns
        #: the command computed from sample k acts over [t_{k+d}, t_{k+d+1})
        self.delay = int(v['command_delay'])
        if self.max_age_samples < self.delay:
            msg = (f'{node_name}.max_command_age = {x["max_command_age"]!r} s is shorter than '
                   f'command_delay = {self.delay} samples: every command would be stale')
            raise ConfigError(msg)
        duration = self.extra['duration']
        self.n_samples = int(round(duration * v['rate_hz'])) + 1 if duration > 0 else 0
        guard_live_changes(self, SECTION, self._apply)

        self.pub_state = self.create_publisher(C.JOINT_STATES.type, C.JOINT_STATES.name,
                                               C.JOINT_STATES.writer_qos())
        self.pub_truth = self.create_publisher(C.GROUND_TRUTH.type, C.GROUND_TRUTH.name,
                                               C.GROUND_TRUTH.writer_qos())
        self.pub_diag = self.create_publisher(C.DIAGNOSTICS.type, C.DIAGNOSTICS.name,
                                              C.DIAGNOSTICS.qos())
        self.pub_clock = (self.create_publisher(C.CLOCK.type, C.CLOCK.name, C.CLOCK.qos())
                          if self.lockstep else None)
        self.pub_applied = self.create_publisher(
            C.APPLIED_CURRENT.type, C.APPLIED_CURRENT.name, C.APPLIED_CURRENT.writer_qos())
        if self.lockstep:
            self._own_clock()
        # raw: the contract's CDR reader takes the command (no Python message built), and
        # the 1 kHz publications below go out as bytes from precompiled writers
        self.sub_cmd = self.create_subscription(C.VALVE_COMMAND.type, C.VALVE_COMMAND.name,
                                                self._on_command, C.VALVE_COMMAND.qos(),
                                                raw=True)
        self.sub_estop = self.create_subscription(C.ESTOP.type, C.ESTOP.name, self._on_estop,
                                                  C.ESTOP.qos())
        self.srv_reset = self.create_service(C.ESTOP_RESET.type, C.ESTOP_RESET.name,
                                             self._on_estop_reset)
        self._state_w = cdr.StateWriter(self.joint)
        self._truth_w = cdr.SignalsWriter(C.GROUND_TRUTH_SIGNALS)
        self._applied_w = cdr.CommandWriter(self.joint)
        self._clock_msg = C.Clock()

        # run state
        self.epoch_ns = 0
        self.k = -1  #: index of the last published sample
        self._r: Reading | None = None  #: reading of sample k (None: the driver failed)
        self._r_pub: Reading | None = None
        self._held = 0.0  #: commanded current latched for the interval being integrated
        self.applied = 0.0  #: current last written to the driver (after the safety layer)
        self.deadline_misses = 0  #: realtime ticks more than half a period late
        self.max_lateness_ns = 0
        self.fault_samples = 0  #: samples not published because the driver failed
        self.driver_open = False
        #: received commands by sample index, until their interval (both modes)
        self._cmds: dict[int, float] = {}
        #: realtime: the newest command already due (index, current): held when one is lost
        self._latest: tuple[int, float] | None = None
        #: sample k was published (k % 1024): a command for a sample that never went out
        #: (a skipped tick, a failed read) cannot be lost, the sample is counted instead
        self._sent = bytearray(1024)
        self._pub_ns = array('q', bytes(8 * 1024))  #: monotonic publish time by k % 1024
        self.rtt = RttHistogram()
        self.lost_commands = 0
        self.published = 0  #: joint_states messages sent (re-publications included)
        self.missed_samples = 0
        self.late_commands = 0
        self.closed_at: int | None = None  #: first sample whose command came back
        self.started = False
        self.handshake = self.lockstep
        self._t_first_ns = 0  #: monotonic time of sample 0 (after the handshake)
        self._t_last_ns = 0
        self._summary_written = False

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._wait_timer = self.create_timer(0.05, self._check_start, clock=steady)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self._hs_timer = None
        self._tick_timer = None
        self._ready_since: float | None = None
        mode = 'lockstep' if self.lockstep else 'realtime'
        self.get_logger().info(
            f'{mode} at {v["rate_hz"]:g} Hz, {self.describe()}, '
            f'{"until shut down" if not self.n_samples else f"{self.n_samples} samples"}; '
            f'safety: |u| <= {v["i_max"]:g} A, position [{x["position_min"]:g}, '
            f'{x["position_max"]:g}] m, |velocity| <= {x["velocity_limit"]:g} m/s, '
            + ('watchdog off (lockstep)' if self.lockstep else
               f'watchdog {x["command_timeout"] * 1e3:g} ms -> {x["safe_current"]:g} A'))

    def describe(self) -> str:
        return type(self.driver).__name__

    def _own_clock(self) -> None:
        """Lockstep: this node *is* the clock.  Its time source would subscribe to the /clock
        it publishes (one more reader per tick, ~100 us of a lockstep sample); instead the
        clock is set directly at every tick (``_publish``)."""
        self._set_clock = take_clock(self)

    # -- parameters ---------------------------------------------------------------------
    def _apply(self, changed: dict[str, Any]) -> None:
        """Live change: rebuild the plant config, keep the state (and the noise stream)."""
        self.values.update(changed)
        cfg = plant_config(self.values)
        reconfigure = getattr(self.driver, 'reconfigure', None)
        if reconfigure is not None:
            reconfigure(cfg)
        self.cfg = cfg
        self.area = cfg.params.A
        self.safety.cfg = SafetyConfig(**{**self.safety.cfg.__dict__, 'i_max': cfg.i_max})
        self.get_logger().info(f'parameters changed: {changed}')

    # -- the driver, safely --------------------------------------------------------------
    def _fault(self, where: str, exc: Exception) -> None:
        now = time.monotonic_ns()
        new = self.safety.fault(f'{where}: {exc}', now)
        try:
            self.driver.safe()
        except Exception:  # noqa: BLE001 - safe() must not raise; if it does, carry on
            pass
        again = self.throttle('fault')
        if new or again:
            self.get_logger().error(
                f'driver fault ({where}): {exc} -> safe state (0 A); retrying')
        if new:
            self._publish_diagnostics()

    def _read(self) -> Reading | None:
        """The driver's reading of this sample, or None (fault: safe state, counted)."""
        try:
            r = self.driver.read()
            if r.faults:
                raise DriverError('device reports ' + ', '.join(r.faults))
            if not (math.isfinite(r.x1) and math.isfinite(r.x2) and math.isfinite(r.x3)):
                raise DriverError(f'non-finite reading {(r.x1, r.x2, r.x3)}')
        except DriverError as exc:
            self._fault('read', exc)
            return None
        if self.safety.fault_text is not None and self.safety.clear_fault(time.monotonic_ns()):
            self.get_logger().info('driver healthy again: commands are applied again')
        return r

    def _on_estop(self, msg: Any) -> None:
        asserted = bool(getattr(msg, 'data', False))
        if self.safety.estop(asserted):
            self.get_logger().error('E-STOP: valve current 0 A (latched until the '
                                    f'{C.ESTOP_RESET.name} service is called)')
            self._publish_diagnostics()
        elif not asserted and self.safety.estopped:
            self.get_logger().warning(f'estop released; still latched until '
                                      f'{C.ESTOP_RESET.name} is called')

    def _on_estop_reset(self, _request: Any, response: Any) -> Any:
        ok, text = self.safety.reset_estop()
        response.success, response.message = ok, text
        if ok:  # (rclpy: one call site, one severity)
            self.get_logger().info(f'estop_reset: {text}')
        else:
            self.get_logger().warning(f'estop_reset: {text}')
        return response

    # -- start-up -----------------------------------------------------------------------
    def _check_start(self) -> None:
        if not self.driver_open:  # reach the device first; retried here until it answers
            try:
                self.driver.open()
            except DriverError as exc:
                self._fault('open', exc)
                return
            self.driver_open = True
            if self.safety.fault_text is not None:
                self.safety.fault_text = None
                self.get_logger().info(f'{self.describe()}: device answers now')
        need = self.extra['wait_for_subscribers']
        ready = (self.pub_state.get_subscription_count() >= 1
                 and self.pub_truth.get_subscription_count() >= need)
        if not self.lockstep:
            ready = ready and self.sub_cmd.get_publisher_count() >= 1
        now = time.monotonic()
        if not ready:
            self._ready_since = None
            return
        if self._ready_since is None:
            self._ready_since = now
        if not self.lockstep and now - self._ready_since < _SETTLE_S:
            return
        self._wait_timer.cancel()  # (destroying a timer inside its own callback upsets
        # the EventsExecutor's timer bookkeeping in rclpy 7.1.6)
        self.started = True
        if self.lockstep:
            self.epoch_ns = 0
            self._publish_next()
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self._hs_timer = self.create_timer(_HANDSHAKE_PERIOD_S, self._republish_first,
                                               clock=steady)
        else:
            # the timer's grid is its creation time + n dt: take the epoch just before it,
            # so a tick is "late" only when it comes a whole period after its sample time
            self.epoch_ns = self.get_clock().now().nanoseconds
            self._tick_timer = self.create_timer(self.dt_ns * 1e-9, self._on_tick)
            self._publish_next()
            self._latch_and_integrate()

    def _republish_first(self) -> None:
        if not self.handshake:
            return
        if self.throttle('t1'):
            self.get_logger().info('waiting for the command for sample 0 (handshake)')
        if self._r_pub is not None:
            self._publish(0, self._r_pub)

    # -- the loop -----------------------------------------------------------------------
    def _publish(self, k: int, r: Reading) -> None:
        """Sample k: ``joint_states`` first (the loop's critical path), then ``/clock``
        (lockstep) and ``sim/ground_truth`` (when the driver knows the truth)."""
        stamp = self.epoch_ns + k * self.dt_ns
        data = self._state_w.pack(stamp, r.x1, r.x2, C.force_from_pressure(self.area, r.x3))
        self._pub_ns[k & 1023] = time.monotonic_ns()
        self._sent[k & 1023] = 1
        self.pub_state.publish(data)
        self.published += 1
        if self.pub_clock is not None:
            self.pub_clock.publish(cdr.clock_cdr(stamp))
            t = self._clock_msg.clock
            t.sec, t.nanosec = divmod(stamp, 1_000_000_000)
            self._set_clock(self._clock_msg)
        if r.truth is not None:
            self.pub_truth.publish(self._truth_w.pack(stamp, r.truth))

    def _publish_next(self) -> None:
        """Read sample ``k + 1`` from the driver, publish it and make it the current one (a
        failed read publishes nothing: the sample is counted in ``fault_samples``)."""
        k = self.k + 1
        r = self._r = self._read()
        if r is not None:
            self._r_pub = r
            self._publish(k, r)
        else:
            self._sent[k & 1023] = 0
            self.fault_samples += 1
        self.k = k
        now = time.monotonic_ns()
        if k == 0:
            self._t_first_ns = now
        self._t_last_ns = now
        if self.n_samples and k >= self.n_samples - 1:
            self._finish()

    def _integrate(self, u: float, *, missed: bool = False) -> None:
        """Hold ``u`` over [t_k, t_{k+1}): through the safety layer to the driver (the sim
        integrates and measures sample k + 1), then ``applied_current`` stamped t_k.

        ``missed``: an interval this process slept through (its tick came whole periods
        late).  The node wrote nothing then, so the device held the current it had last been
        given, as an output stage does: ``self.applied`` is written again, outside the safety
        layer, which could not have acted either; its watchdog judges the silence from the
        first tick the node is awake for.  (Offline, a 20 ms freeze of the plant process
        costs 12 um RMS e1 this way, and 150 um if 0 A were applied from its start.)"""
        if not missed:
            self._held = u
        sl = self.safety
        r = self._r
        trips = sl.counters.watchdog_trips
        if missed:
            a = self.applied
        elif r is None:  # no valid reading for this sample: nothing to judge the limits by
            sl.counters.written += 1
            sl.counters.fault_samples += 1
            a = 0.0
        else:
            a = sl.apply(u, r.x1, r.x2, time.monotonic_ns(),
                         self.epoch_ns + self.k * self.dt_ns)
        if sl.counters.watchdog_trips != trips and self.throttle('wd'):  # (all counted)
            self.get_logger().warning(
                f'watchdog: no valid valve_command for {sl.last_trip_latency_s * 1e3:.2f} ms '
                f'(> {sl.cfg.command_timeout_s * 1e3:g} ms) at sample {self.k}: '
                f'{sl.cfg.safe_current:g} A until a command answers sample {self.k} or later')
        self.applied = a
        try:
            self.driver.write(a)
        except DriverError as exc:
            self._fault('write', exc)
            self.applied = 0.0
        self.pub_applied.publish(self._applied_w.pack(self.epoch_ns + self.k * self.dt_ns,
                                                      self.applied))
        if sl.flags in ('position_limit', 'velocity_limit') and self.throttle('t7'):
            self.get_logger().warning(f'{sl.flags.replace("_", " ")}: refused {u:.6g} A at '
                                      f'x1 = {r.x1:.6g} m, x2 = {r.x2:.6g} m/s')
        if r is not None and r.truth is not None:
            x = r.truth
            if not (abs(x[0]) < 1.0 and abs(x[2]) < 10.0 * self.cfg.params.Ps):
                if self.throttle('t2'):
                    self.get_logger().warning(f'plant state out of range at sample {self.k}: '
                                              f'x = {x[:3]}')

    def _on_tick(self) -> None:
        if self.finished or self.done:
            return
        now = self.get_clock().now().nanoseconds
        due = (now - self.epoch_ns) // self.dt_ns
        if due <= self.k:
            return
        late = now - self.epoch_ns - (self.k + 1) * self.dt_ns  #: behind sample k + 1's time
        if late > self.max_lateness_ns:
            self.max_lateness_ns = late
        if late > self.dt_ns // 2:  # (late by whole periods also skips samples: missed)
            self.deadline_misses += 1
        last = self.n_samples - 1 if self.n_samples else -1
        # late by whole periods: sample k + 1 is never published (but the run's last one is,
        # late, so that a run ends at its planned sample)
        while due > self.k + 1 and self.k + 1 != last:
            self.k += 1
            self._sent[self.k & 1023] = 0
            self.missed_samples += 1
            self._latch(self.k)  # (what was due, and what is lost, counted as on time)
            self._integrate(self.applied, missed=True)
            if self.throttle('t3'):
                self.get_logger().warning(f'late tick: skipped sample {self.k}')
        self._publish_next()
        if not self.done:
            self._latch_and_integrate()

    def _latch_and_integrate(self) -> None:
        """Realtime, right after sample k: hold the command for k - d over [t_k, t_k+1)."""
        self._latch(self.k)
        self._integrate(self._held)

    def _latch(self, k: int) -> None:
        """Realtime: the command for sample k - d acts over [t_k, t_k+1).

        If it is not there, that is a lost command and the newest command received so far
        for an earlier sample is held (zero-order hold of the latest command: a late one is
        used from the next interval on rather than never).  Before sample d: 0 A."""
        j = k - self.delay
        if j < 0:
            self._held = 0.0
            return
        cmds = self._cmds
        if cmds:
            due = [i for i in cmds if i <= j]
            if due:
                i = max(due)
                self._latest = (i, cmds[i])
                for old in due:
                    del cmds[old]
        latest = self._latest
        if latest is not None and latest[0] == j:
            self._held = latest[1]
            return
        if latest is not None:
            self._held = latest[1]
        if self.closed_at is not None and self._sent[j & 1023] and j >= self.closed_at:
            self.lost_commands += 1
            if self.throttle('t4'):
                self.get_logger().warning(
                    f'no command for sample {j} at t_{k}: holding {self._held:.6g} A '
                    f'(from sample {latest[0] if latest else "-"}; '
                    f'{self.lost_commands} lost)')

    @property
    def done(self) -> bool:
        return bool(self.n_samples) and self.k >= self.n_samples - 1

    def _reject(self, reason: str, text: str) -> None:
        n = self.safety.reject(reason)
        if self.throttle('t5'):
            self.get_logger().warning(f'rejected valve_command ({reason}, '
                                      f'{self.safety.counters.as_dict()["rejected_total"]} '
                                      f'rejected so far, {n} of this kind): {text}')

    def _on_command(self, data: bytes) -> None:
        now = time.monotonic_ns()
        try:
            stamp, u = cdr.read_command_cdr(data, self.joint)
        except C.ContractError as exc:
            self._reject('malformed', str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - e.g. a stamp field out of range
            self._reject('malformed', repr(exc))
            return
        if not self.started:
            self._reject('before_start', f'stamp {stamp} ns before sample 0')
            return
        j, rem = divmod(stamp - self.epoch_ns, self.dt_ns)
        if rem or j < 0:
            self._reject('off_grid', f'stamp {stamp} ns is not a sample time')
            return
        if j > self.k:
            self._reject('future', f'stamp of sample {j}, newest published is {self.k}')
            return
        if j < self.k - self.max_age_samples:
            self._reject('stale', f'stamp of sample {j}, {self.k - j} samples old '
                         f'(> max_command_age)')
            return
        if not self.lockstep:  # old by the clock as well: after a stall of this process, k
            try:               # lags the clock, and what queued up meanwhile looks young by k
                C.check_stamp(stamp, time.time_ns(), 'valve_command',
                              max_age_ns=self.max_age_ns, future_ns=self.max_age_ns)
            except C.ContractError as exc:
                self._reject('stale', f'{exc} (> max_command_age)')
                return
        if not self.lockstep and self.safety.command_received(now, stamp) and self.throttle('wd2'):
            self.get_logger().info(f'valve_command resumed (sample {j}): watchdog cleared '
                                   f'({self.safety.counters.watchdog_trips} trips so far)')
        if self.lockstep and (j in self._cmds or j < self.k - self.delay):
            return  # a reply to a re-published (handshake) sample
        if self.k - j < 1024:
            self.rtt.add(now - self._pub_ns[j & 1023])
        if self.closed_at is None:
            self.closed_at = j
        if self.lockstep:
            self._cmds[j] = u
            if self.handshake and j == 0:
                self.handshake = False
                if self._hs_timer is not None:
                    self._hs_timer.cancel()
                self._t_first_ns = time.monotonic_ns()
            self._advance_lockstep()
        else:
            if j < self.k - self.delay:  # its interval has begun: used from the next one
                self.late_commands += 1
                if self._latest is None or j > self._latest[0]:
                    self._latest = (j, u)
            elif j not in self._cmds:
                self._cmds[j] = u

    def _advance_lockstep(self) -> None:
        if self.handshake:
            return
        while not self.done and not self.finished:
            need = self.k - self.delay
            if need >= 0:
                u = self._cmds.pop(need, None)
                if u is None:
                    return
            else:
                u = 0.0
            self._integrate(u)
            self._publish_next()

    # -- reporting ----------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        samples = self.k + 1 - self.missed_samples  # published once each
        wall = (self._t_last_ns - self._t_first_ns) * 1e-9
        return {
            'mode': 'lockstep' if self.lockstep else 'realtime',
            'samples': samples,
            'last_sample': self.k,
            'wall_s': wall,
            'rate_hz': (samples - 1) / wall if samples > 1 and wall > 0 else None,
            'lost_commands': self.lost_commands,
            'late_commands': self.late_commands,
            'missed_samples': self.missed_samples,
            'commands_received': self.rtt.n,
            'rtt_p50_s': self.rtt.percentile(0.50),
            'rtt_p99_s': self.rtt.percentile(0.99),
            'rtt_max_s': self.rtt.max_ns * 1e-9 if self.rtt.n else None,
            'loop_closed_at_sample': self.closed_at,
            'done': self.done,
            'deadline_misses': self.deadline_misses,
            'max_tick_lateness_s': self.max_lateness_ns * 1e-9,
            'unpublished_samples': self.fault_samples,  # failed reads
            'applied_current': self.applied,
            'realtime_priority_applied': getattr(self, 'realtime_priority_applied', 0),
            **self.safety.status(),
        }

    def _write_summary(self) -> None:
        path = self.extra['summary_file']
        if not path:
            return
        tmp = f'{path}.tmp{os.getpid()}'
        with open(tmp, 'w', encoding='utf-8') as f:
            json.dump(self.summary(), f, indent=1)
        os.replace(tmp, path)

    def _finish(self) -> None:
        s = self.summary()
        self.get_logger().info(
            f'run complete: {s["samples"]} samples in {s["wall_s"]:.3f} s '
            f'({s["rate_hz"] or 0:.1f} samples/s), {self.lost_commands} lost commands, '
            f'RTT p50 {1e6 * (s["rtt_p50_s"] or 0):.0f} us, p99 '
            f'{1e6 * (s["rtt_p99_s"] or 0):.0f} us')
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        self._write_summary()
        self._summary_written = True
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        s = self.summary()
        message = 'done' if s['done'] else ('running' if self.started else 'waiting')
        arr = diagnostic_array(self, message, s, ok=not self.lost_commands)
        st = arr.status[0]
        state = self.safety.state()
        if state == 'fault':
            st.level = DiagnosticStatus.ERROR
            st.message = f'driver fault: {self.safety.fault_text}'
        elif state in ('estop', 'watchdog'):
            st.level = max(st.level, DiagnosticStatus.WARN)
            st.message = f'{message}; {state}'
        self.pub_diag.publish(arr)

    def close(self) -> None:
        if self.started and not self._summary_written:
            self._write_summary()
        try:
            self.driver.safe()
            self.driver.close()
        except Exception as exc:  # noqa: BLE001 - at exit: report, do not mask the exit
            self.get_logger().warning(f'driver close: {exc}')


class SimNode(PlantNode):
    """The simulated EHA: ``PlantNode`` over ``SimDriver`` (``eha_sim.plant.Plant``)."""

    def make_driver(self, values: dict[str, Any]) -> Driver:
        return SimDriver(plant_config(values))

    @property
    def plant(self) -> Any:
        return self.driver.plant

    def describe(self) -> str:
        v = self.values
        return (f'load case {v["load_case"]}, noise {"on" if v["noise"] else "off"} '
                f'(seed {v["seed"]}), {self.plant.substeps} substeps/sample')


def main(args: list[str] | None = None) -> int:
    return run_node(lambda args: SimNode(args=args), args, 'eha_sim')


if __name__ == '__main__':
    sys.exit(main())
