"""``eha run``'s in-process monitor node: joins ``sim/ground_truth`` and ``controller_state``."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from eha_msgs_py import cdr
from eha_msgs_py import contract as C

__all__ = ['Monitor']


class Monitor:
    """In-process listener: joins ``sim/ground_truth`` and ``controller_state`` by stamp."""

    def __init__(self, domain: int, rate_hz: float) -> None:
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
        self.truth: dict[int, tuple[float, float]] = {}  #: stamp -> (x1, mL), unjoined
        self.ctrl: dict[int, tuple[float, float, float]] = {}  #: stamp -> (x1d, u, mL_hat)
        self.rows: list[tuple[int, float, float, float, float, float]] = []
        self.truth_count = 0  #: distinct samples (a re-published sample counts once)
        self.truth_last: int | None = None
        self.joined_last: int | None = None
        self.first_stamp: int | None = None
        self.sum_sq = 0.0
        self.n_sq = 0
        # controller_state first; sim/ground_truth only once that one has matched the
        # controller: the sim starts when it sees our ground-truth subscription, so by then
        # both are matched and no sample of either topic is missed (volatile durability).
        # raw subscriptions: the values are read straight from the CDR bytes (about half the
        # receive cost of building Python messages, and this process shares the 2 cores)
        gt = [n for n, _ in C.GROUND_TRUTH_SIGNALS]
        cs = [n for n, _ in C.CONTROLLER_SIGNALS]
        self._i_x1, self._i_mL = gt.index('x1'), gt.index('mL')
        self._i_x1d, self._i_u, self._i_mL_hat = cs.index('x1d'), cs.index('u'), cs.index('mL_hat')
        self._ctrl_sub = self.node.create_subscription(
            C.CONTROLLER_STATE.type, C.CONTROLLER_STATE.name, self._on_ctrl,
            C.CONTROLLER_STATE.qos(), raw=True)
        self._truth_sub: Any = None
        self._matched_at: float | None = None
        self.truth_first: int | None = None
        self._arm_timer = self.node.create_timer(0.02, self._arm)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self.errors = 0
        self.first_error: str | None = None
        self.thread = threading.Thread(target=self._spin, name='eha-run-monitor', daemon=True)
        self.thread.start()

    def _arm(self) -> None:
        if self._truth_sub is not None:
            return
        if self._ctrl_sub.get_publisher_count() < 1:
            self._matched_at = None
            return
        # our side has matched; give the controller's side (its own discovery of us) time
        now = time.monotonic()
        if self._matched_at is None:
            self._matched_at = now
        if now - self._matched_at >= 0.5:
            self._truth_sub = self.node.create_subscription(
                C.GROUND_TRUTH.type, C.GROUND_TRUTH.name, self._on_truth, C.GROUND_TRUTH.qos(),
                raw=True)
            self._arm_timer.cancel()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # noqa: BLE001 - keep monitoring; reported at the end
                self.errors += 1
                if self.first_error is None:
                    self.first_error = repr(exc)

    def _join(self, stamp: int, x1: float, mL: float, x1d: float, u: float, mL_hat: float
              ) -> None:
        if self.first_stamp is None:
            self.first_stamp = self.truth_first if self.truth_first is not None else stamp
        self.rows.append((stamp, x1, x1d, u, mL, mL_hat))
        if self.joined_last is None or stamp > self.joined_last:
            self.joined_last = stamp
        if (stamp - self.first_stamp) >= 0.1e9:
            e = x1 - x1d
            self.sum_sq += e * e
            self.n_sq += 1

    def _on_truth(self, data: bytes) -> None:
        stamp, p = cdr.read_signals_cdr(data)
        x1, mL = p[self._i_x1], p[self._i_mL]
        with self.lock:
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
        stamp, p = cdr.read_signals_cdr(data)
        c = (p[self._i_x1d], p[self._i_u], p[self._i_mL_hat])
        with self.lock:
            t = self.truth.pop(stamp, None)
            if t is None:
                self.ctrl[stamp] = c
            else:
                self._join(stamp, t[0], t[1], *c)

    def progress(self) -> tuple[int, float | None]:
        with self.lock:
            rms = math.sqrt(self.sum_sq / self.n_sq) if self.n_sq else None
            return self.truth_count, rms

    def caught_up(self, n: int) -> bool:
        """``n`` samples seen and the newest one joined with its controller_state."""
        with self.lock:
            return self.truth_count >= n and self.joined_last == self.truth_last

    def arrays(self) -> dict[str, Any]:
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

    def close(self) -> None:
        import rclpy

        self._stop = True
        self.thread.join(5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
