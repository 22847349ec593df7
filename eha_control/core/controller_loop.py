"""The controller node's decisions, pure: references, messages of samples, horizons, losses.

``eha_control.ros.controller_node.ControllerNode`` only translates messages and timers;
``ControllerLoop`` decides, and is unit-tested without ROS:

* every measured sample of a ``joint_state_series`` message is observed once, in order
  (``Controller.observe``); after the newest sample of a message the controller plans a
  horizon (``Controller.plan``) and the loop returns the ``valve_command`` to send and the
  ``controller_state`` rows of the message's samples;
* the horizon needs the reference at its samples (+ ``lead_s``).  When a needed time is not
  among the points received, the latest point before it is extrapolated with its derivatives
  (Taylor, third order) in realtime; in lockstep only exact points are used (bit-exact with
  ``offline.simulate``).  With no point at or before a needed time: lockstep waits for it;
  realtime waits until the next message arrives, then observes the waiting one without a
  command (``dropped``: the plant rides on the horizon it holds);
* a message whose newest sample was answered already (the sim's start-up handshake
  re-publishes its first message) gets the same command again, and is not observed twice;
* ``check_states(now)``: no valid message for ``state_timeout`` is a lost state (reported
  once); when samples come back, the plan restarts from the 0 A the plant's watchdog applied.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from eha_control.core.controller import Controller, RefSample

__all__ = ['Command', 'ControllerLoop', 'ReferenceBuffer', 'Sample']

#: one measured sample as it comes: (stamp_ns, x1 m, x2 m/s, force N)
Sample = tuple[int, float, float, float]


class ReferenceBuffer:
    """Reference points by time [ns]: exact look-up, else Taylor from the latest earlier one."""

    def __init__(self, keep_ns: int) -> None:
        self.keep_ns = keep_ns
        self.points: dict[int, RefSample] = {}
        self.times: list[int] = []  #: sorted

    def add(self, samples: Sequence[tuple[int, RefSample]]) -> None:
        """Points (time_ns, (x1d, x1d', x1d'', x1d'''))."""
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
        needed time is beyond the newest point (lockstep: wait for it rather than guess).
        """
        exact = self.points.get(t_ns)
        if exact is not None:
            return exact
        times = self.times
        if not times or (t_ns > times[-1] and not extrapolate):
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

    def earliest(self) -> tuple[int, RefSample] | None:
        """The earliest point held."""
        return (self.times[0], self.points[self.times[0]]) if self.times else None


@dataclass
class Command:
    """What the node publishes for one message: the horizon and the samples' state rows."""

    answered_ns: int  #: the stamp of the newest sample of the message it answers
    currents: list[tuple[int, float]]  #: (sample stamp_ns, current A); [] for no command
    #: per sample of the message: (stamp_ns, e1, x1d, mL_hat, tau_L_hat, x3_star, u)
    state_rows: list[tuple[float, ...]]
    repeat: bool = False  #: the same command again (a re-published message)


class ControllerLoop:
    """One controller on messages of samples (see the module doc)."""

    def __init__(self, ctrl: Controller, *, dt_ns: int, horizon: int, lockstep: bool,
                 area: float, keep_ns: int = 1_000_000_000) -> None:
        self.ctrl = ctrl
        self.dt_ns = dt_ns
        self.horizon = horizon
        self.lockstep = lockstep
        self.area = area
        self.lead_ns = round(ctrl.cfg.lead_s * 1e9)
        self.delay = ctrl.cfg.delay_comp
        self.refs = ReferenceBuffer(keep_ns=max(keep_ns, 50 * dt_ns))
        self.waiting: deque[list[Sample]] = deque()
        self.origin_ns: int | None = 0 if lockstep else None
        self.last_answered: int | None = None  #: newest sample a command was sent for
        self.last_command: Command | None = None
        self.dropped = 0  #: messages observed without a command (no reference in time)
        self.failures = 0  #: plans that failed (a diverged state): 0 A sent
        self.saturated = 0  #: planned currents at the limit
        self.processed = 0  #: messages answered
        self.samples = 0  #: samples observed
        #: per planned sample: (current, x3*), for the controller_state rows
        self._planned: dict[int, tuple[float, float]] = {}
        self._d = ctrl.cfg.model.d

    # -- inputs ----------------------------------------------------------------------
    def reference(self, points: Sequence[tuple[int, RefSample]]) -> list[Command]:
        """New reference points; the messages that waited for them, answered."""
        self.refs.add(points)
        if self.waiting:
            return self._process()
        self.refs.prune(self.last_answered if self.last_answered is not None else 0)
        return []

    def message(self, samples: Sequence[Sample]) -> list[Command]:
        """A ``joint_state_series`` message (samples in order); the commands to send."""
        newest = samples[-1][0]
        last = self.waiting[-1][-1][0] if self.waiting else self.last_answered
        if last is not None and newest <= last:
            if newest == self.last_answered and not self.waiting and self.last_command:
                c = self.last_command
                return [Command(c.answered_ns, c.currents, [], repeat=True)]
            return []
        if self.origin_ns is None:
            self.origin_ns = samples[0][0]
        self.waiting.append(list(samples))
        return self._process()

    def restart(self) -> None:
        """Samples come back after a loss: the plant's watchdog held 0 A meanwhile."""
        self.ctrl.assume_applied(0.0)

    # -- the step ----------------------------------------------------------------------
    def sample_index(self, stamp: int) -> int:
        """The sample index of a stamp (on the grid from the first sample)."""
        return (stamp - (self.origin_ns or 0)) // self.dt_ns

    def first_needed(self, newest: int) -> int:
        """The time [ns] of the first reference point the horizon after sample ``newest``
        needs (its first applied sample, ``lead_s`` ahead)."""
        return newest + self.delay * self.dt_ns + self.lead_ns

    def _horizon_refs(self, newest: int) -> list[RefSample] | None:
        first = self.first_needed(newest)
        at, extrapolate = self.refs.at, not self.lockstep
        refs = []
        for i in range(self.horizon):
            r = at(first + i * self.dt_ns, extrapolate)
            if r is None:
                if extrapolate and i == 0:
                    early = self.refs.earliest()
                    if early is not None and first < early[0]:
                        r = early[1]  # before the reference's first point: its first value
                if r is None:
                    return None
            refs.append(r)
        return refs

    def _process(self) -> list[Command]:
        out = []
        while self.waiting:
            samples = self.waiting[0]
            refs = self._horizon_refs(samples[-1][0])
            if refs is None:
                if self.lockstep or len(self.waiting) == 1:
                    break  # wait for the reference
                self.waiting.popleft()
                # the estimators see every sample, commanded or not; no command goes out
                out.append(Command(samples[-1][0], [], self._observe(samples)))
                self.dropped += 1
                continue
            self.waiting.popleft()
            out.append(self._answer(samples, refs))
        self.refs.prune(self.last_answered if self.last_answered is not None else 0)
        return out

    def _observe(self, samples: Sequence[Sample]) -> list[tuple[float, ...]]:
        ctrl, area, d = self.ctrl, self.area, self._d
        rows = []
        planned = self._planned
        for stamp, y1, y2, force in samples:
            k = self.sample_index(stamp)
            here = self.refs.at(stamp, True)  # x1d'' at the sample: the observer's correction
            ctrl.observe(y1, y2, force / area, k, here[2] if here is not None else None)
            x1d = here[0] if here is not None else math.nan
            mL_hat = ctrl.mL_hat
            u, x3s = planned.pop(k, (0.0, math.nan))
            rows.append((stamp, y1 - x1d, x1d, mL_hat, mL_hat * math.sin(d * y1), x3s, u))
        self.samples += len(samples)
        return rows

    def _answer(self, samples: Sequence[Sample], refs: list[RefSample]) -> Command:
        rows = self._observe(samples)
        ctrl, dt = self.ctrl, self.dt_ns
        newest = samples[-1][0]
        try:
            currents = ctrl.plan(refs)
            if not all(math.isfinite(u) for u in currents):
                raise ArithmeticError(f'non-finite current in {currents!r}')
            pressures = ctrl.pressures
        except (ArithmeticError, ValueError):  # a diverged state (inf, nan)
            self.failures += 1
            currents, pressures = [0.0] * len(refs), [math.nan] * len(refs)
            ctrl.assume_applied(0.0)
        first = ctrl.first_planned()
        lim = ctrl.cfg.i_max
        planned = self._planned
        for i, (u, x3s) in enumerate(zip(currents, pressures)):
            planned[first + i] = (u, x3s)
            if abs(u) >= lim:
                self.saturated += 1
        for k in [k for k in planned if k <= ctrl.k]:
            del planned[k]
        first_ns = newest + self.delay * dt
        cmd = Command(newest, [(first_ns + i * dt, u) for i, u in enumerate(currents)], rows)
        self.last_answered, self.last_command = newest, cmd
        self.processed += 1
        return cmd
