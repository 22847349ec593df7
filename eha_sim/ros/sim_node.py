"""``eha_sim`` node: the simulated EHA on the topic contract (``eha_msgs_py.contract``).

``PlantNode`` is the plant side shared by the sim and every hardware driver.  It translates
messages and timers; the decisions are in pure modules: the sample clock, the messages of
samples and command admission in ``eha_sim.plant_loop.PlantLoop``, the e-stop, faults and
limits in ``eha_sim.safety.SafetyLayer``, and which current each sample gets (the horizons,
the watchdog) in the device (``eha_sim.horizon.HorizonBuffer``: inside ``SimDriver`` for the
sim, in the device for a hardware driver).

Per message of samples (``samples_per_message``, M) the node publishes
``joint_state_series`` (the loop's input), ``applied_current`` and, when the device knows it,
``sim/ground_truth``; ``joint_states`` carries the newest sample at ``joint_states_rate`` for
the standard tools.  Every ``valve_command`` is admitted or refused (counted), saturated and
forwarded to the device; the plant takes them from one controller session (``frame_id``) at a
time, until that one is silent for ``session_timeout`` (default: ``command_timeout``;
``PlantLoop.admit``).  A ``DriverError`` puts the plant in its safe state (0 A, an error
log line, an ERROR on ``/diagnostics``) and it keeps trying; it never exits for a device
fault.  ``SimNode`` is ``PlantNode`` over ``SimDriver``; ``eha_sim.ros.driver_node.DriverNode``
is the same node over a UDP device.

Modes (``use_sim_time``):

* realtime (``use_sim_time: false``): a timer wakes the node once per message (M sample
  periods, phased so that it fires at the time of each message's newest sample); the device
  has applied and measured every sample due by then, each at its own sample time, and the
  node publishes them.  A late wake-up publishes more messages at once; no sample is lost.
* lockstep (``use_sim_time: true``): the sim owns ``/clock`` (one tick per message) and
  integrates sample k only once the command due for it has arrived, so a run is
  deterministic and equals ``eha_control.analysis.offline.simulate`` at the same timing.
  Start-up handshake: the first message (and its ``/clock``) is re-published every 0.1 s
  until its command comes back, so late discovery cannot lose it.

Lifecycle (``rclpy.lifecycle``, as ros2_control's hardware components and the common drivers):
the node is a managed node with the standard services (``~/change_state``, ``~/get_state``,
...).  ``configure`` opens the device (a failure is logged and answered FAILURE: the manager
may retry); ``activate`` enables the valve, and the loop starts (the start-up waits below run
only while active); ``deactivate`` drives it to 0 A and latches it there (the device keeps
being read: every sample is published, its source SAFE, as an inactive ros2_control component
is still read); ``activate`` again enables it; ``cleanup`` closes the device (nothing is read
until ``configure`` again: the samples of the pause then come as after a late wake-up);
``shutdown`` puts it in its safe state, closes it, and the process ends.  No current leaves
the plant before ``activate``: a ``valve_command`` is refused (``rejected_inactive``) and
nothing is applied.  ``autostart`` (default true): the node walks configure and activate
itself (retrying configure until the device answers), so ``ros2 run`` and a launch file
without a manager work as before; ``eha run`` sets it false and drives the transitions through
the services (``eha_control.ros.monitor.PlantLifecycle``).  The lifecycle state is on
``/diagnostics`` (``lifecycle_state``).

Node-local parameters (besides the schema's ``eha_sim`` section): ``duration`` [s] (stop after
``round(duration * rate) + 1`` samples; 0 = until shut down), ``summary_file`` (JSON written
when the run ends and at exit), ``wait_for_subscribers`` (``sim/ground_truth`` subscriptions
to wait for before sample 0), ``joint_states_rate`` and the safety layer's (see
``docs/hardware.md``).  The run's figures go to ``/diagnostics`` at 1 Hz.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from eha_control.params.node_local import PLANT_EXTRAS, SAFETY_EXTRAS, Extra
from eha_control.ros.parameters import (ConfigError, declare_extras, declare_schema,
                                        guard_live_changes)
from eha_control.ros.runtime import Throttle, diagnostic_array, run_node, take_clock
from eha_msgs_py import cdr
from eha_msgs_py import contract
from eha_sim.config import plant_config
from eha_sim.driver import Driver, DriverError, Reading, SimDriver
from eha_sim.horizon import SOURCES, UNCOVERED, HorizonBuffer
from eha_sim.plant_loop import PlantLoop, PlantTiming
from eha_sim.safety import SafetyConfig, SafetyLayer

__all__ = ['EXTRAS', 'PlantNode', 'SAFETY_EXTRAS', 'SimNode', 'main']

SECTION = 'eha_sim'
#: the node-local parameters of every plant node (run length, safety layer, scheduling;
#: defined in eha_control.params.node_local, where eha run and the params checks read them)
EXTRAS = PLANT_EXTRAS
_HANDSHAKE_PERIOD_S = 0.1
_SETTLE_S = 0.3  #: realtime: let the other endpoint pairs match after ours did
#: at exit: longest wait for the readers' acknowledgement of the samples.  A Fast DDS
#: reliable writer heartbeats every 3 s, and a reader acknowledges, and asks again for what
#: it lost, only at a heartbeat: a shorter wait gave a lagging reader no chance to repair
#: the run's tail (a lockstep test lost its last 37 ground-truth samples, 2 of 24 runs
#: under load, with 2 s)
_ACK_WAIT_S = 3.5
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE
ERROR = TransitionCallbackReturn.ERROR


def _transition(fn: Any) -> Any:
    """A lifecycle callback that logs what it raises (rclpy turns an exception into ERROR
    without a word) and answers ERROR: the node then goes through ``on_error``."""
    def callback(self: PlantNode, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return fn(self, state)
        except Exception as exc:  # noqa: BLE001 - reported, then the state machine's error path
            self.get_logger().error(f'lifecycle {fn.__name__[3:]} from {state.label}: {exc!r}')
            return ERROR
    callback.__name__ = fn.__name__
    callback.__doc__ = fn.__doc__
    return callback


class PlantNode(LifecycleNode):
    """The plant side on the contract around one ``Driver`` (see the module doc)."""

    kind = 'plant'  #: for the start-up log line

    def make_driver(self, values: dict[str, Any]) -> Driver:  # pragma: no cover - abstract
        """The device this node drives (built once the safety layer and the clock exist)."""
        raise NotImplementedError

    def __init__(self, args: Sequence[str] | None = None, node_name: str = 'eha_sim',
                 extras: Sequence[Extra] = EXTRAS, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.values = v = declare_schema(self, SECTION, args, extras)
        self.extra = x = declare_extras(self, extras, args)
        self.throttle = Throttle(1.0)
        self.lockstep = bool(self.get_parameter('use_sim_time').value)
        self.finished = False
        self.exit_code = 0
        self.joint = v['joint_name']
        self.cfg = plant_config(v)
        self.area = self.cfg.params.A
        self._check_config(node_name)
        self._build_loop(v, x)
        batch, delay = self.timing.batch, self.timing.delay
        n_samples = self.timing.n_samples
        self.epoch_mono = 0  #: monotonic time of sample 0 (realtime: the device clock)
        self.driver = self.make_driver(v)
        if self.lockstep and not getattr(self.driver, 'supports_lockstep', False):
            msg = (f'use_sim_time: true (lockstep) needs a driver that waits for every '
                   f'command; {type(self.driver).__name__} runs in real time only')
            raise ConfigError(msg)
        guard_live_changes(self, SECTION, self._apply)
        self._make_endpoints()
        self._make_writers(v, x)
        self.started = False
        self.driver_open = False
        self.active = False  #: lifecycle 'active': the valve may carry current
        self._autostart = bool(x['autostart'])  #: still to walk configure -> activate itself
        # no current before activate: the device is safe from the start (the UDP driver's
        # first frames, in configure, carry ENABLE = 0)
        self.driver.safe()
        self._guard_change_state()
        self.handshake = self.lockstep
        self._summary_written = False
        self._last_reading: Reading | None = None
        self.fault_samples = 0
        self.source_counts = [0] * len(SOURCES)  #: samples by where their current came from
        self._last_rx_ns: int | None = None  #: receipt of the newest command admitted
        self.watchdog_trips = 0
        self._cpu_first: float | None = None
        self._cpu_end: float | None = None
        self._end_ns: int | None = None
        self.max_lateness_ns = 0
        self.late_wakeups = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._handshake = int(x['wait_for_readers'])  #: recorders to wait for (-1: off)
        self._wait_timer = self.create_timer(0.05 if self._handshake < 0 else 0.01,
                                             self._check_start, clock=steady)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self._hs_timer = None
        self._tick_timer = None
        self._ready_since: float | None = None
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "realtime"} at {v["rate_hz"]:g} Hz, '
            f'{batch} samples per message, command deadline {delay} samples, '
            f'{self.describe()}, '
            f'{"until shut down" if not n_samples else f"{n_samples} samples"}; '
            f'lifecycle: {"autostart" if self._autostart else "waits for configure"}; safety: '
            f'|u| <= {v["i_max"]:g} A, position [{x["position_min"]:g}, '
            f'{x["position_max"]:g}] m, |velocity| <= {x["velocity_limit"]:g} m/s, '
            + ('watchdog off (lockstep)' if self.lockstep else
               f'watchdog {x["command_timeout"] * 1e3:g} ms -> {x["safe_current"]:g} A'))

    def _build_loop(self, v: dict[str, Any], x: dict[str, Any]) -> None:
        """The safety layer, the loop's timing and bookkeeping, the device's horizons."""
        self.safety = SafetyLayer(SafetyConfig(
            i_max=v['i_max'], command_timeout_s=x['command_timeout'],
            safe_current=x['safe_current'], position_min=x['position_min'],
            position_max=x['position_max'], velocity_limit=x['velocity_limit'],
            fault_holdoff_s=x['fault_holdoff'], watchdog=not self.lockstep))
        self.dt_ns = round(1e9 / v['rate_hz'])
        batch, delay = int(v['samples_per_message']), int(v['command_delay'])
        duration = x['duration']
        n_samples = int(round(duration * v['rate_hz'])) + 1 if duration > 0 else 0
        self.timing = PlantTiming(self.dt_ns, batch, delay, n_samples,
                                  max(1, round(x['max_command_age'] * 1e9 / self.dt_ns)),
                                  session_timeout_ns=int(
                                      (x['session_timeout'] or x['command_timeout']) * 1e9))
        self.loop = PlantLoop(self.timing)
        self.device = HorizonBuffer(
            delay, batch, None if self.lockstep else int(x['command_timeout'] * 1e9),
            uncovered=x['safe_current'])

    def _make_writers(self, v: dict[str, Any], x: dict[str, Any]) -> None:
        """The CDR writers of the topics it publishes, and how often each goes out."""
        batch = self.timing.batch
        self._state_w = cdr.StateSeriesWriter(self.joint)
        self._truth_w = cdr.SignalSeriesWriter(contract.GROUND_TRUTH_SIGNALS)
        self._applied_w = cdr.SignalSeriesWriter(contract.APPLIED_SIGNALS)
        self._joint_states_w = cdr.StateWriter(self.joint)
        rate = x['joint_states_rate']
        #: every how many messages joint_states carries the newest sample (0: never)
        self._joint_states_every = (max(1, round(v['rate_hz'] / batch / rate)) if rate > 0
                                    else 0)
        obs = x['observation_samples']
        #: samples per applied_current / sim/ground_truth message (0: one per loop message)
        self._obs_samples = (0 if self.lockstep or obs <= batch
                             else -(-obs // batch) * batch)
        self._obs_rows: list[Reading] = []  #: observation samples waiting for their message

    def _check_config(self, node_name: str) -> None:
        v, x = self.values, self.extra
        if abs(x['safe_current']) > v['i_max']:
            msg = (f'{node_name}.safe_current = {x["safe_current"]!r} is not allowed: '
                   f'|safe_current| must not exceed i_max = {v["i_max"]!r}')
            raise ConfigError(msg)
        if x['position_min'] >= x['position_max']:
            msg = (f'{node_name}.position_min = {x["position_min"]!r} must be below '
                   f'position_max = {x["position_max"]!r}')
            raise ConfigError(msg)
        period = v['samples_per_message'] / v['rate_hz']
        if not self.get_parameter('use_sim_time').value and x['command_timeout'] <= period:
            msg = (f'{node_name}.command_timeout = {x["command_timeout"]!r} s is not longer '
                   f'than one message period ({period:g} s: samples_per_message / rate_hz): '
                   'every sample between two commands would be uncovered')
            raise ConfigError(msg)

    def _make_endpoints(self) -> None:
        pub = self.create_publisher
        per_s = 1e9 / (self.timing.batch * self.dt_ns)  # messages per second
        self.pub_series = pub(contract.JOINT_STATE_SERIES.type, contract.JOINT_STATE_SERIES.name,
                              contract.JOINT_STATE_SERIES.writer_qos(per_s))
        self.pub_truth = pub(contract.GROUND_TRUTH.type, contract.GROUND_TRUTH.name,
                             contract.GROUND_TRUTH.writer_qos(per_s))
        self.pub_applied = pub(contract.APPLIED_CURRENT.type, contract.APPLIED_CURRENT.name,
                               contract.APPLIED_CURRENT.writer_qos(per_s))
        self.pub_joint_states = pub(contract.JOINT_STATES.type, contract.JOINT_STATES.name,
                                    contract.JOINT_STATES.qos())
        self.pub_diag = pub(contract.DIAGNOSTICS.type, contract.DIAGNOSTICS.name,
                            contract.DIAGNOSTICS.qos())
        self.pub_clock = (pub(contract.CLOCK.type, contract.CLOCK.name, contract.CLOCK.qos())
                          if self.lockstep else None)
        if self.lockstep:  # this node *is* the clock: set it directly at every message
            self._set_clock = take_clock(self)
            self._clock_msg = contract.Clock()
        # raw: the contract's CDR reader takes the command (no Python message built), and
        # the publications go out as bytes from precompiled writers
        self.sub_cmd = self.create_subscription(
            contract.VALVE_COMMAND.type, contract.VALVE_COMMAND.name, self._on_command,
            contract.VALVE_COMMAND.qos(), raw=True)
        self.sub_estop = self.create_subscription(contract.ESTOP.type, contract.ESTOP.name,
                                                  self._on_estop, contract.ESTOP.qos())
        self.srv_reset = self.create_service(contract.ESTOP_RESET.type,
                                             contract.ESTOP_RESET.name, self._on_estop_reset)

    def describe(self) -> str:
        """The driver, for the start-up log line."""
        return type(self.driver).__name__

    def start_sample_clock(self) -> int:
        """Realtime start: the monotonic time of sample 0 [ns], one period from the return
        (the tick timer is created then).  A hardware driver node adopts the device's clock
        here (``eha_sim.ros.driver_node``)."""
        return time.monotonic_ns() + self.dt_ns

    def sample_clock(self) -> int:
        """Realtime: the monotonic time of sample 0 now [ns] (a driver node follows the
        device's clock; the sim's is fixed at the start)."""
        return self.epoch_mono

    def sample_time(self, k: int) -> int | None:
        """The device's time of sample ``k`` (monotonic ns); None in lockstep."""
        return None if self.lockstep else self.epoch_mono + k * self.dt_ns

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
        new = self.safety.fault(f'{where}: {exc}', time.monotonic_ns())
        try:
            self.driver.safe()
        except Exception:  # noqa: BLE001 - safe() must not raise; if it does, carry on
            pass
        if new or self.throttle('driver_fault'):
            self.get_logger().error(
                f'driver fault ({where}): {exc} -> safe state (0 A); retrying')
        if new:
            self._publish_diagnostics()

    def _read(self, until: int) -> list[Reading]:
        """The device's samples up to ``until`` ([] when it cannot be read: safe state,
        counted).  A sample the device reports a fault with is a fault too, but it is
        published (the device measured it and applied its safe 0 A over it); a non-finite
        one is not."""
        try:
            readings = self.driver.read(until)
        except DriverError as exc:
            self._fault('read', exc)
            return []
        faulty = next((r for r in readings if r.faults), None)
        if faulty is not None:
            self._fault('read', DriverError('device reports ' + ', '.join(faulty.faults)))
        bad = [r for r in readings
               if not (math.isfinite(r.x1) and math.isfinite(r.x2) and math.isfinite(r.x3))]
        if bad:
            r = bad[0]
            self._fault('read', DriverError(f'non-finite reading {(r.x1, r.x2, r.x3)}'))
            readings = [r for r in readings
                        if math.isfinite(r.x1) and math.isfinite(r.x2) and math.isfinite(r.x3)]
        if faulty is not None or bad:
            return readings
        if self.safety.fault_text is not None and self.safety.clear_fault(time.monotonic_ns()):
            self._enable()
            self.get_logger().info('driver healthy again: commands are applied again'
                                   + ('' if self.active else ' once active'))
        return readings

    def _on_estop(self, msg: Any) -> None:
        asserted = bool(getattr(msg, 'data', False))
        if self.safety.estop(asserted):
            self.driver.safe()
            self.get_logger().error('E-STOP: valve current 0 A (latched until the '
                                    f'{contract.ESTOP_RESET.name} service is called)')
            self._publish_diagnostics()
        elif not asserted and self.safety.estopped:
            self.get_logger().warning(f'estop released; still latched until '
                                      f'{contract.ESTOP_RESET.name} is called')

    def _on_estop_reset(self, _request: Any, response: Any) -> Any:
        ok, text = self.safety.reset_estop()
        response.success, response.message = ok, text
        if ok:
            self._enable()
            self.get_logger().info(f'estop_reset: {text}')
        else:
            self.get_logger().warning(f'estop_reset: {text}')
        return response

    # -- lifecycle ----------------------------------------------------------------------
    @property
    def lifecycle_state(self) -> str:
        """The lifecycle state's label ('unconfigured', 'inactive', 'active', 'finalized',
        or a transition state while one runs)."""
        return str(self._state_machine.current_state[1])

    def _guard_change_state(self) -> None:
        """``~/change_state`` for a transition the current state does not have answers
        ``success: false`` (as rclcpp does).  rclpy 7.1.6 raises out of the service callback
        instead: no answer (``ros2 lifecycle set`` waits for ever), and the exception leaves
        the executor's ``spin_once``, which would end the node."""
        srv = getattr(self, '_service_change_state', None)
        if srv is None:
            return
        inner = srv.callback

        def change_state(request: Any, response: Any) -> Any:
            state = self.lifecycle_state
            try:
                return inner(request, response)
            except _rclpy.RCLError as exc:
                t = request.transition
                self.get_logger().warning(f'change_state {t.label or t.id} refused in state '
                                          f'{state}: {exc}')
                response.success = False
                return response
        srv.callback = change_state

    def _enable(self) -> None:
        """The valve carries current again, if nothing holds it safe: active, no e-stop
        latched, no driver fault."""
        if self.active and not self.safety.holding:
            self.driver.enable()

    def _autostep(self) -> bool:
        """``autostart``: configure (retried at the wait timer's pace until the device
        answers), then activate; True once active (then a manager owns the transitions)."""
        if self.lifecycle_state == 'unconfigured' and self.trigger_configure() != SUCCESS:
            return False
        if self.lifecycle_state == 'inactive':
            self.trigger_activate()
        if self.lifecycle_state != 'active':
            return False
        self._autostart = False
        return True

    @_transition
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Open the device (the UDP link, for a driver); the valve stays at 0 A."""
        try:
            self.driver.open()
        except DriverError as exc:
            self._fault('open', exc)
            return FAILURE
        self.driver.safe()
        self.driver_open = True
        if self.safety.fault_text is not None:
            self.safety.fault_text = None
            self.get_logger().info(f'{self.describe()}: device answers now')
        self.get_logger().info(f'configured ({state.label} -> inactive): device open, 0 A '
                               'until activate')
        if self.started and self.lockstep:  # reopened after a cleanup: resume reading
            self._advance_lockstep()
        self._publish_diagnostics()
        return SUCCESS

    @_transition
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Enable the valve; the loop starts (or goes on) and commands are applied."""
        self.active = True
        self._enable()
        held = f' (held at 0 A: {self.safety.state()})' if self.safety.holding else ''
        self.get_logger().info(f'active: the valve is enabled{held}'
                               + ('' if self.started else '; the loop starts once its readers '
                                  'are there'))
        self._publish_diagnostics()
        return SUCCESS

    @_transition
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """0 A, latched until activate; the device is still read (samples SAFE)."""
        self._make_safe()
        self.get_logger().info('inactive: 0 A, latched until activate; commands are refused')
        self._publish_diagnostics()
        return SUCCESS

    @_transition
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close the device (nothing is read until configure)."""
        self._make_safe(close=True)
        self.get_logger().info('cleaned up: device closed')
        self._publish_diagnostics()
        return SUCCESS

    @_transition
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Safe, closed, and the process ends (``finished``: the summary is written at exit
        if the run had started)."""
        self._make_safe(close=True)
        self.get_logger().info(f'shut down from {state.label}: 0 A, device closed; exiting')
        self.finished = True
        return SUCCESS

    @_transition
    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: safe, closed, back to unconfigured."""
        self._make_safe(close=True)
        self.get_logger().error(f'lifecycle error in {state.label}: 0 A, device closed, '
                                'unconfigured')
        return SUCCESS

    def _make_safe(self, *, close: bool = False) -> None:
        """Not active: 0 A latched (the node's horizon buffer and the driver); ``close``: the
        device closed too."""
        self.active = False
        self.device.disable()
        self.driver.safe()
        if close and self.driver_open:
            self.driver_open = False
            self.driver.close()

    # -- start-up -----------------------------------------------------------------------
    def _check_start(self) -> None:
        if self._autostart and not self._autostep():
            return
        if not self.active or not self.driver_open:
            return
        now = time.monotonic()
        if not self._loop_ready():
            self._ready_since = None
            return
        if self._ready_since is None:
            self._ready_since = now
        if self._handshake < 0 and not self.lockstep and now - self._ready_since < _SETTLE_S:
            return
        if not self.lockstep:
            try:
                epoch_mono = self.start_sample_clock()
            except DriverError as exc:
                self._fault('start', exc)
                return
        self._wait_timer.cancel()  # (destroying a timer inside its own callback upsets
        # the EventsExecutor's timer bookkeeping in rclpy 7.1.6)
        self.started = True
        if self.lockstep:
            self._advance_lockstep()
            self._hs_timer = self.create_timer(_HANDSHAKE_PERIOD_S, self._republish_first,
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            # sample 0 is one period from now; the timer's grid is its creation time + n M dt,
            # so it fires at the time of each message's newest sample
            period = self.timing.batch * self.dt_ns
            self.epoch_mono = epoch_mono
            self.loop.epoch_ns = (self.get_clock().now().nanoseconds
                                  + epoch_mono - time.monotonic_ns())
            self._tick_timer = self.create_timer(period * 1e-9, self._on_tick)

    def _loop_ready(self) -> bool:
        """Every reader sample 0 must reach is matched (see ``wait_for_readers``)."""
        need = self.extra['wait_for_subscribers']
        if self.pub_truth.get_subscription_count() < need:
            return False
        if not self.lockstep and self.sub_cmd.get_publisher_count() < 1:
            return False
        rec = self._handshake
        if rec < 0:  # off: one joint_state_series reader, then _SETTLE_S
            return self.pub_series.get_subscription_count() >= 1
        # the controller (it subscribes once its own writers are matched) and, in realtime,
        # the reference (it takes its t = 0 from the first sample; likewise), and the
        # recorders on every topic of the sample
        loop = 1 if self.lockstep else 2
        return (self.pub_series.get_subscription_count() >= loop + rec
                and self.pub_applied.get_subscription_count() >= rec
                and (not self._joint_states_every
                     or self.pub_joint_states.get_subscription_count() >= rec)
                and (self.pub_clock is None
                     or self.pub_clock.get_subscription_count() >= 1 + rec))

    def _republish_first(self) -> None:
        if not self.handshake:
            return
        if self.throttle('handshake'):
            self.get_logger().info('waiting for the command for the first message (handshake)')
        if self._first_message is not None:
            self._publish(self._first_message, again=True)

    # -- the loop -----------------------------------------------------------------------
    def _on_tick(self) -> None:
        if self.finished or self.loop.done or not self.driver_open:
            return
        now = time.monotonic_ns()
        self.epoch_mono = self.sample_clock()
        due = self.loop.due(now - self.epoch_mono, self.dt_ns // 2)
        # late against the time of the next message's newest sample (when it was due)
        expected = self.epoch_mono + (self.loop.published + self.timing.batch) * self.dt_ns
        late = now - expected
        self.max_lateness_ns = max(self.max_lateness_ns, late)
        if late > self.timing.batch * self.dt_ns:
            self.late_wakeups += 1
        self._process(due)

    def _process(self, until: int) -> None:
        """The device's samples up to ``until``: publish every message they complete."""
        counts = self.source_counts
        for r in self._read(until):
            counts[r.source] += 1
            if r.source == UNCOVERED and (self._last_reading is None
                                          or self._last_reading.source != UNCOVERED):
                self.watchdog_trips += 1
                if self.throttle('watchdog'):
                    self.get_logger().warning(
                        f'watchdog: no fresh command covers sample {r.k}: '
                        f'{self.extra["safe_current"]:g} A until a command answers it or a '
                        'later one')
            self._last_reading = r
            rows = self.loop.add(r)
            if rows is not None:
                self._publish(rows)
        if self.loop.done and not self.finished:
            self._finish()

    _first_message: list[Reading] | None = None

    def _publish(self, rows: list[Reading], *, again: bool = False) -> None:
        """One message of samples: ``joint_state_series`` first (the loop's critical path),
        then ``/clock`` (lockstep), ``applied_current``, ``sim/ground_truth`` and, every so
        many messages, ``joint_states``."""
        loop, dt = self.loop, self.dt_ns
        k0 = rows[0].k
        stamp = loop.stamp(k0)
        offsets = [(r.k - k0) * dt for r in rows]  # (a device may have lost a sample)
        area = self.area
        values = []
        for r in rows:
            values += (r.x1, r.x2, area * r.x3)
        self.pub_series.publish(self._state_w.pack(stamp, values, offsets))
        if not again:  # (the handshake's re-publication is the same message)
            loop.published_message(rows, time.monotonic_ns())
        if self._first_message is None:
            self._first_message = rows
            self._cpu_first = time.process_time()
        newest = loop.stamp(rows[-1].k)
        if self.pub_clock is not None:
            self.pub_clock.publish(cdr.clock_cdr(newest))
            t = self._clock_msg.clock
            t.sec, t.nanosec = divmod(newest, 1_000_000_000)
            self._set_clock(self._clock_msg)
        if not again:
            if self._obs_samples:
                self._obs_rows += rows
                if len(self._obs_rows) >= self._obs_samples or loop.done:
                    self._publish_observations()
            else:
                self._publish_observations(rows)
        every = self._joint_states_every
        if every and loop.messages % every == 0:
            r = rows[-1]
            self.pub_joint_states.publish(self._joint_states_w.pack(newest, r.x1, r.x2,
                                                                    area * r.x3))
        flags = self.safety.flags
        if flags in ('position_limit', 'velocity_limit') and self.throttle('limits'):
            r = rows[-1]
            self.get_logger().warning(f'{flags.replace("_", " ")}: current refused at x1 = '
                                      f'{r.x1:.6g} m, x2 = {r.x2:.6g} m/s')

    def _publish_observations(self, rows: list[Reading] | None = None) -> None:
        """``applied_current`` and ``sim/ground_truth`` for ``rows`` (None: the samples
        waiting, see ``observation_samples``)."""
        if rows is None:
            rows, self._obs_rows = self._obs_rows, []
        if not rows:
            return
        dt = self.dt_ns
        k0 = rows[0].k
        stamp = self.loop.stamp(k0)
        offsets = [(r.k - k0) * dt for r in rows]
        applied = []
        for r in rows:
            applied += (r.applied, float(r.source))
        self.pub_applied.publish(self._applied_w.pack(stamp, applied, offsets))
        if rows[0].truth is not None:
            truth = []
            for r in rows:
                truth += r.truth
            self.pub_truth.publish(self._truth_w.pack(stamp, truth, offsets))

    def _advance_lockstep(self) -> None:
        """Lockstep: integrate as far as the commands that have arrived allow."""
        loop = self.loop
        last = loop.last_sample()
        k = loop.published + len(loop.rows) + 1  # the next sample to read
        until = k - 1
        while (last is None or until < last) and loop.ready(until + 1):
            until += 1
        if until >= k:
            self._process(until)

    def _reject(self, reason: str, text: str) -> None:
        n = self.safety.reject(reason)
        if self.throttle(f'reject_{reason}'):
            self.get_logger().warning(
                f'rejected valve_command ({reason}, {n} of this kind): {text}')

    def _on_command(self, data: bytes) -> None:
        rx = time.monotonic_ns()
        try:
            answered, session, points = cdr.read_horizon_cdr(data, self.joint)
        except contract.ContractError as exc:
            self._reject('malformed', str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - e.g. a stamp field out of range
            self._reject('malformed', repr(exc))
            return
        if not self.started:
            if self.active:
                self._reject('before_start', f'answers {answered} ns before the first sample')
            else:
                self._reject('inactive', f'lifecycle state {self.lifecycle_state}: no current '
                             'before activate')
            return
        now_sample = (None if self.lockstep else
                      self.loop.stamp((rx - self.epoch_mono) // self.dt_ns))
        horizon = self.loop.admit(answered, points, rx, now_sample, session)
        if isinstance(horizon, str):
            if horizon == 'foreign_session':
                self._reject(horizon, f'from session {session!r}: the plant takes commands '
                             f'from {self.loop.session!r} until it is silent for '
                             'session_timeout')
            elif horizon != 'duplicate':  # (a reply to a re-published handshake message)
                self._reject(horizon, f'answers sample stamp {answered} ns, newest '
                             f'published {self.loop.stamp(self.loop.published)} ns')
            return
        if self.loop.session_changes != self._session_changes:
            self._session_changed()
        self._last_rx_ns = rx
        if not self.active:  # (admitted to the loop: lockstep goes on, every sample SAFE)
            self._reject('inactive', f'lifecycle state {self.lifecycle_state}: 0 A latched '
                         'until activate')
            currents = None
        else:
            currents = self.safety.admit(horizon.currents)
        if currents is not None:
            try:
                self.driver.send(type(horizon)(horizon.answered, horizon.first,
                                               tuple(currents), rx))
            except DriverError as exc:
                self._fault('send', exc)
        if self.lockstep:
            if self.handshake:
                self.handshake = False
                if self._hs_timer is not None:
                    self._hs_timer.cancel()
            if self.driver_open:
                self._advance_lockstep()

    _session_changes = 0

    def _session_changed(self) -> None:
        """A controller session took the plant (the first, or after the holder fell silent)."""
        self._session_changes = self.loop.session_changes
        old, new, silent_ns = self.loop.last_change or (None, '', 0)
        if old is None:
            self.get_logger().info(f'commands from controller session {new!r}; other sessions '
                                   'are refused while it is not silent for session_timeout')
        else:
            self.get_logger().warning(
                f'controller session {new!r} takes over from {old!r}, silent for '
                f'{silent_ns * 1e-6:.1f} ms (> session_timeout)')

    # -- reporting ----------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """The run's figures: samples, sources, commands, RTT, safety (the summary file)."""
        out = {'mode': 'lockstep' if self.lockstep else 'realtime',
               'lifecycle_state': self.lifecycle_state}
        out.update(self.loop.summary())
        out.update(self.device_summary())
        out.update({
            'max_wakeup_lateness_s': self.max_lateness_ns * 1e-9,
            'late_wakeups': self.late_wakeups,
            'unread_samples': self.fault_samples,
            'applied_current': self._last_reading.applied if self._last_reading else 0.0,
            'realtime_priority_applied': getattr(self, 'realtime_priority_applied', 0),
            'stroke_contacts': getattr(getattr(self.driver, 'plant', None),
                                       'stroke_contacts', None),
            'first_publish_mono_ns': self.loop.first_pub_ns,
            # the newest command's receipt on the sample clock (realtime): sample index
            'last_command_rx_sample': ((self._last_rx_ns - self.epoch_mono) / self.dt_ns
                                       if self._last_rx_ns is not None and not self.lockstep
                                       else None),
            'cpu_percent': self._cpu_percent(),
        })
        out.update(self.safety.status())
        return out

    def _cpu_percent(self) -> float | None:
        """This process's CPU from the first message to now (or the run's end), % of a core."""
        loop = self.loop
        if self._cpu_first is None or loop.first_pub_ns is None:
            return None
        end_cpu = self._cpu_end if self._cpu_end is not None else time.process_time()
        end_ns = self._end_ns if self._end_ns is not None else time.monotonic_ns()
        wall = (end_ns - loop.first_pub_ns) * 1e-9
        return 100.0 * (end_cpu - self._cpu_first) / wall if wall > 0 else None

    def device_summary(self) -> dict[str, Any]:
        """The samples by the source of their current (as the device reported them), and
        the watchdog's trips."""
        out: dict[str, Any] = {f'samples_{name}': n
                               for name, n in zip(SOURCES, self.source_counts)}
        out['watchdog_trips'] = self.watchdog_trips
        out['stale_after_trip'] = self.device.stale_after_trip
        return out

    def _write_summary(self) -> None:
        path = self.extra['summary_file']
        if not path:
            return
        tmp = f'{path}.tmp{os.getpid()}'
        with open(tmp, 'w', encoding='utf-8') as f:
            json.dump(self.summary(), f, indent=1)
        os.replace(tmp, path)

    def _finish(self) -> None:
        self._publish_observations()  # the last, partial observation message
        self._cpu_end, self._end_ns = time.process_time(), time.monotonic_ns()
        s = self.summary()
        counts = ', '.join(f'{s.get(f"samples_{n}", 0)} {n}' for n in SOURCES)
        self.get_logger().info(
            f'run complete: {s["samples_published"]} samples in {s["wall_s"]:.3f} s '
            f'({s["rate_hz"] or 0:.1f} samples/s; {counts}), RTT p50 '
            f'{1e6 * (s["rtt_p50_s"] or 0):.0f} us, p99 {1e6 * (s["rtt_p99_s"] or 0):.0f} us')
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        self._write_summary()
        self._summary_written = True
        self._publish_diagnostics()
        self.finished = True  # (close() waits for the readers before the process goes)

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        s = self.summary()
        message = 'done' if s['done'] else ('running' if self.started else 'waiting')
        if not self.active and not s['done']:
            message = f'{s["lifecycle_state"]}: 0 A'
        arr = diagnostic_array(self, message, s, ok=not s.get('samples_uncovered'))
        st = arr.status[0]
        state = self.safety.state()
        if state == 'fault':
            st.level = DiagnosticStatus.ERROR
            st.message = f'driver fault: {self.safety.fault_text}'
        elif state == 'estop' or (self._last_reading is not None
                                  and self._last_reading.source == UNCOVERED):
            st.level = max(st.level, DiagnosticStatus.WARN)
            st.message = f'{message}; {"estop" if state == "estop" else "watchdog"}'
        self.pub_diag.publish(arr)

    def close(self) -> None:
        """At exit: the summary (if the run started), every reader's acknowledgement of the
        samples published (a reliable writer that goes takes the samples it still holds for
        a reader that lags with it: at most 3.5 s for all of them; a reader acknowledges at the
        writer's next heartbeat, or by going away), the device safe and closed."""
        if self.started and not self._summary_written:
            self._write_summary()
        try:
            self._publish_observations()  # stopped early: the samples still waiting
        except Exception as exc:  # noqa: BLE001 - at exit (context gone): report, go on
            self.get_logger().warning(f'last observation message not sent: {exc!r}')
        from rclpy.duration import Duration

        end = time.monotonic() + _ACK_WAIT_S
        try:
            # /diagnostics too: its last status says 'done', which ends the control side of a
            # two-host run (eha run --only control) that did not see the series stop otherwise
            for pub in (self.pub_series, self.pub_applied, self.pub_truth, self.pub_diag):
                left = max(0.0, end - time.monotonic())
                if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                    self.get_logger().warning(
                        f'{pub.topic_name}: not every reader acknowledged the last samples '
                        f'within {_ACK_WAIT_S:g} s of the end; a reader that lags this much '
                        'loses them when this node goes')
        except (KeyboardInterrupt, RuntimeError) as exc:  # a second stop signal: go now
            self.get_logger().warning(f'not waiting for the readers any longer: {exc!r}')
        try:
            self.driver.safe()
            self.driver.close()
        except Exception as exc:  # noqa: BLE001 - at exit: report, do not mask the exit
            self.get_logger().warning(f'driver close: {exc}')


class SimNode(PlantNode):
    """The simulated EHA: ``PlantNode`` over ``SimDriver`` (``eha_sim.plant.Plant``)."""

    def make_driver(self, values: dict[str, Any]) -> Driver:
        """The plant model behind the node's own device (its horizon buffer)."""
        return SimDriver(plant_config(values), self.device, self.safety, self.sample_time)

    @property
    def plant(self) -> Any:
        """The simulated plant."""
        return self.driver.plant

    def describe(self) -> str:
        """Load case, noise and integration, for the start-up log line."""
        v = self.values
        return (f'load case {v["load_case"]}, noise {"on" if v["noise"] else "off"} '
                f'(seed {v["seed"]}), {self.plant.substeps} substeps/sample')


def main(args: list[str] | None = None) -> int:
    """The ``eha_sim_node`` console script."""
    return run_node(lambda args: SimNode(args=args), args, 'eha_sim')


if __name__ == '__main__':
    sys.exit(main())
