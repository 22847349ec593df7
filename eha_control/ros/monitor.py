"""``eha run``'s in-process monitor node: progress from ``/diagnostics``, optionally the run.

The monitor takes no per-sample subscription.  It always reads the plant's ``/diagnostics``
(1 Hz: the samples published, the sources of their currents) for the progress lines.  When
``eha run`` records no bag (``--no-record``), it also joins ``sim/ground_truth`` and
``controller_state`` (messages of samples, raw CDR) by sample stamp for the run's metrics;
with a bag, the metrics come from the bag's report instead, and the monitor costs the loop
almost nothing.

With ``manage`` (the plant's node name; ``eha run`` starts the plant with ``autostart: false``)
it is also the plant's lifecycle manager (``PlantLifecycle``): configure, then activate,
through the plant's real ``change_state`` service, as ``ros2 lifecycle set`` would.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from eha_msgs_py import cdr
from eha_msgs_py import contract

__all__ = ['Monitor', 'PlantLifecycle']


class Monitor:
    """A node in its own context and thread (see the module doc)."""

    def __init__(self, domain: int, rate_hz: float, *, series: bool,
                 handshake: bool = False, manage: str | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions

        self.dt_ns = round(1e9 / rate_hz)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('eha_run_monitor', context=self.context)
        self.lock = threading.Lock()
        self.plant_diag: dict[str, str] = {}  #: the plant's newest /diagnostics values
        #: every node's newest /diagnostics values, by node (hardware_id)
        self.node_diag: dict[str, dict[str, str]] = {}
        self.truth: dict[int, tuple[float, float]] = {}  #: stamp -> (x1, mL), unjoined
        self.ctrl: dict[int, tuple[float, float, float]] = {}  #: stamp -> (x1d, u, mL_hat)
        self.rows: list[tuple[int, float, float, float, float, float]] = []
        self.truth_count = 0
        self.truth_first: int | None = None
        self.truth_last: int | None = None
        self.joined_last: int | None = None
        self.errors = 0
        self.first_error: str | None = None
        self.series = series
        self._diag_sub = self.node.create_subscription(
            contract.DIAGNOSTICS.type, contract.DIAGNOSTICS.name, self._on_diag,
            contract.DIAGNOSTICS.qos())
        gt = [n for n, _ in contract.GROUND_TRUTH_SIGNALS]
        cs = [n for n, _ in contract.CONTROLLER_SIGNALS]
        self._i_x1, self._i_mL = gt.index('x1'), gt.index('mL')
        self._i_x1d, self._i_u, self._i_mL_hat = cs.index('x1d'), cs.index('u'), cs.index('mL_hat')
        self._ctrl_sub: Any = None
        self._truth_sub: Any = None
        self._matched_at: float | None = None
        self._arm_timer = None
        if series:
            # controller_state first; sim/ground_truth only once that one has matched the
            # controller: the sim starts when it sees our ground-truth subscription, so by
            # then both are matched and no sample of either topic is missed.  ``handshake``
            # (the nodes' wait_for_readers): the controller subscribes to the samples only
            # once its controller_state has our reader, and the sim waits for that: both now
            self._ctrl_sub = self.node.create_subscription(
                contract.CONTROLLER_STATE.type, contract.CONTROLLER_STATE.name, self._on_ctrl,
                contract.CONTROLLER_STATE.qos(), raw=True)
            if handshake:
                self._truth_sub = self._subscribe_truth()
            else:
                self._arm_timer = self.node.create_timer(0.02, self._arm)
        #: the plant's lifecycle manager (its client and timer exist before the executor)
        self.lifecycle = PlantLifecycle(self.node, manage) if manage else None
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, name='eha-run-monitor', daemon=True)
        self.thread.start()

    @staticmethod
    def subscriptions(*, series: bool) -> int:
        """The ``sim/ground_truth`` and ``controller_state`` subscriptions a monitor makes
        (before it exists: ``eha run`` starts the nodes first)."""
        return 1 if series else 0

    @property
    def watchers(self) -> int:
        """The ``sim/ground_truth`` and ``controller_state`` subscriptions it makes."""
        return self.subscriptions(series=self.series)

    def _arm(self) -> None:
        if self._truth_sub is not None:
            return
        if self._ctrl_sub.get_publisher_count() < 1:
            self._matched_at = None
            return
        now = time.monotonic()  # our side has matched; give the controller's side time
        if self._matched_at is None:
            self._matched_at = now
        if now - self._matched_at >= 0.5:
            self._truth_sub = self._subscribe_truth()
            self._arm_timer.cancel()

    def _subscribe_truth(self) -> Any:
        return self.node.create_subscription(
            contract.GROUND_TRUTH.type, contract.GROUND_TRUTH.name, self._on_truth,
            contract.GROUND_TRUTH.qos(), raw=True)

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # noqa: BLE001 - keep monitoring; reported at the end
                self.errors += 1
                if self.first_error is None:
                    self.first_error = repr(exc)

    def _on_diag(self, msg: Any) -> None:
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            with self.lock:
                self.node_diag[st.hardware_id] = values
                if st.hardware_id == 'eha_sim':
                    self.plant_diag = values

    def _join(self, stamp: int, x1: float, mL: float, x1d: float, u: float, mL_hat: float
              ) -> None:
        if x1d != x1d:  # (NaN) a sample before the reference's first point: not a tracked one
            return
        self.rows.append((stamp, x1, x1d, u, mL, mL_hat))
        if self.joined_last is None or stamp > self.joined_last:
            self.joined_last = stamp

    def _on_truth(self, data: bytes) -> None:
        _names, points = cdr.read_signal_series_cdr(data, contract.GROUND_TRUTH.name)
        with self.lock:
            for stamp, p in points:
                x1, mL = p[self._i_x1], p[self._i_mL]
                if self.truth_last is None or stamp > self.truth_last:
                    self.truth_count += 1
                    self.truth_last = stamp
                    if self.truth_first is None:
                        self.truth_first = stamp
                c = self.ctrl.pop(stamp, None)
                if c is None:
                    self.truth[stamp] = (x1, mL)
                else:
                    self._join(stamp, x1, mL, *c)

    def _on_ctrl(self, data: bytes) -> None:
        _names, points = cdr.read_signal_series_cdr(data, contract.CONTROLLER_STATE.name)
        with self.lock:
            for stamp, p in points:
                c = (p[self._i_x1d], p[self._i_u], p[self._i_mL_hat])
                t = self.truth.pop(stamp, None)
                if t is None:
                    self.ctrl[stamp] = c
                else:
                    self._join(stamp, t[0], t[1], *c)

    def samples_published(self) -> int:
        """The plant's published samples, from its newest ``/diagnostics``."""
        with self.lock:
            v = self.plant_diag.get('samples_published')
        try:
            return int(v) if v is not None else 0
        except ValueError:
            return 0

    def diag(self, node: str = 'eha_sim') -> dict[str, str]:
        """A node's newest ``/diagnostics`` values (default: the plant's)."""
        with self.lock:
            return dict(self.plant_diag if node == 'eha_sim' else self.node_diag.get(node, {}))

    def caught_up(self, n: int) -> bool:
        """Series mode: ``n`` samples seen and the newest one joined (else: always)."""
        if not self.series:
            return True
        with self.lock:
            return self.truth_count >= n and self.joined_last == self.truth_last

    def arrays(self) -> dict[str, Any]:
        """The joined samples (series mode) as arrays, k = sample index from the first."""
        import numpy as np

        with self.lock:
            rows = sorted(set(self.rows))
        if not rows:
            return {}
        a = np.array(rows, dtype=float)
        s0 = self.truth_first if self.truth_first is not None else rows[0][0]  # sample 0
        k = np.array([round((r[0] - s0) / self.dt_ns) for r in rows])
        return {'k': k, 'x1': a[:, 1], 'x1d': a[:, 2], 'u': a[:, 3], 'mL': a[:, 4],
                'mL_hat': a[:, 5]}

    def rms_so_far(self) -> float | None:
        """Series mode: RMS e1 over the joined samples from 0.1 s on."""
        with self.lock:
            if not self.rows or self.truth_first is None:
                return None
            t0 = self.truth_first + 100_000_000
            e = [r[1] - r[2] for r in self.rows if r[0] >= t0]
        return math.sqrt(sum(v * v for v in e) / len(e)) if e else None

    def close(self) -> None:
        """Stop the thread and the node (idempotent; what it collected stays readable)."""
        import rclpy

        if self._stop:
            return  # (closed already: the data stay)
        self._stop = True
        self.thread.join(5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class PlantLifecycle:
    """``eha run``'s lifecycle manager of the plant: configure, then activate, through the
    plant's ``<node>/change_state`` service (``lifecycle_msgs/srv/ChangeState``).

    It runs in the monitor's executor thread, with no fixed wait: a 10 ms timer sends
    configure once the service is there, sends activate once configure has answered, and
    stops once the plant is active; a configure that fails (a device that does not answer
    yet) is sent again.  ``events`` holds what happened, for ``eha run``'s progress lines;
    ``deactivate`` (from another thread) asks for 0 A before ``eha run`` stops an unfinished
    run.
    """

    PERIOD_S = 0.01

    def __init__(self, node: Any, plant: str) -> None:
        from lifecycle_msgs.srv import ChangeState

        self.node = node
        self.plant = plant
        self._srv = ChangeState
        self.client = node.create_client(ChangeState, f'{plant}/change_state')
        self.state = 'unconfigured'  #: as far as the answers tell
        self.failures = 0  #: configure answered FAILURE (retried)
        self.events: list[str] = []  #: transitions done (appended; read by eha run)
        self._t0 = time.monotonic()
        self._step: tuple[str, Any] | None = None  #: (transition, future) in flight
        self._lock = threading.Lock()
        self._timer = node.create_timer(self.PERIOD_S, self._poll)

    def _send(self, transition: str) -> Any:
        from lifecycle_msgs.msg import Transition

        req = self._srv.Request(transition=Transition(label=transition))
        return self.client.call_async(req)

    def _note(self, text: str) -> None:
        with self._lock:
            self.events.append(f'{self.plant} {text} ({time.monotonic() - self._t0:.2f} s)')

    def _poll(self) -> None:
        if self._step is None:
            if self.state == 'active' or not self.client.service_is_ready():
                return
            transition = 'configure' if self.state == 'unconfigured' else 'activate'
            self._step = (transition, self._send(transition))
            return
        transition, fut = self._step
        if not fut.done():
            return
        self._step = None
        res = fut.result()
        if res is not None and res.success:
            self.state = 'inactive' if transition == 'configure' else 'active'
            self._note('configured' if transition == 'configure' else 'active')
            if self.state == 'active':
                self._timer.cancel()
        else:
            self.failures += 1
            if self.failures in (1, 10) or self.failures % 100 == 0:
                self._note(f'{transition} failed ({self.failures}x so far; retrying: see its '
                           'log)')

    def take_events(self) -> list[str]:
        """The events since the last call."""
        with self._lock:
            out, self.events = self.events, []
        return out

    def deactivate(self, timeout_s: float = 1.0) -> bool:
        """Ask an active plant for 0 A (deactivate); True if it answered success.  Safe from
        another thread while the monitor spins."""
        if self.state != 'active' or not self.client.service_is_ready():
            return False
        fut = self._send('deactivate')
        end = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        res = fut.result() if fut.done() else None
        ok = bool(res is not None and res.success)
        if ok:
            self.state = 'inactive'
        return ok
