"""The sampled controller: observer + law + delay compensation + current limit — no ROS.

``Controller`` runs the laws of ``eha_control.core.laws`` at the sample rate:

* Remark 2's previous-sample sign of u in the division of eq. (11) (or, with
  ``sign_mode='numerator'``, the exact sign: the denominator is positive, so sgn(u) is the
  sign of the bracket);
* the load-torque observer eq. (18) (``observer.py``), its estimate entering the laws as
  tau_L = mL_hat sin(d x1);
* compensation of ``delay_comp`` samples of transport delay: the state is predicted with the
  controller's model over the commands already in flight, and the law is evaluated at the
  time the new command will act (reference lead);
* optionally (``flow_adapt``) an on-line estimate theta_hat of the valve-flow gain (plant's
  gamma kv sqrt(Ps - sgn(u) x3) over the model's, see ``flow_adapt.py``): the current of
  (11) is divided by theta_hat and the prediction uses the flow theta_hat q_m;
* the current limit;
* commands as horizons (packetized predictive control, Quevedo & Nesic 2011): after the newest
  measured sample k, ``plan`` predicts the state to k + delay_comp over the currents already
  planned for those samples, then evaluates the law at each of ``horizon`` samples from there,
  stepping the model with each current in turn (the estimates held).  The plan is kept by
  sample index: it is the commands in flight of the next horizon's prediction, and the
  command each measured interval ran with for the flow estimator.

Issue 14 (no resonance band), three terms, each switchable (``eha_control.params``):

* ``flow_adapt_regression: position``: theta is estimated from the position increment
  (``flow_adapt.PositionFlowEstimator``: exact over the hold interval, so the aliased hydraulic
  mode cannot bias it);
* ``observer_hold_correction``: the observer is fed the pressure sample less the offset
  kappa x1d''(t_k) that the ringing of the zero-order-hold steps puts into it
  (``observer.hold_correction_gain``); ``observe`` takes x1d''(t_k) from its caller;
* ``feedback_filter``: the discrete design's state feedback K (x - xd) goes through a
  first-order low-pass (``laws.discrete_law``'s ``filter_gain``).  Its state is indexed by
  planned sample like the plan itself: along a horizon it advances sample by sample with the
  predicted states, and a horizon starting at sample j starts from the state the previous
  horizon planned for j - 1 (that horizon's current is what the plant ran with up to j - 1),
  or, when none planned j - 1 (after lost messages), from the newest state planned (held).

The same class runs one loop on floats (the nodes, ``eha sim``) or N loops on NumPy arrays
(``backend=VECTOR``, ``eha robust``): every piece of arithmetic is a ``@kernel``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from eha_control.core.backend import SCALAR, Backend, isfinite, kernel, sel
from eha_control.core.flow_adapt import FlowGainEstimator, PositionFlowEstimator
from eha_control.core.laws import (CascadeGains, cascade_law, discrete_law, discrete_poles,
                                   place_discrete, sigma_from_gains, sigma_from_poles, sigma_law,
                                   zoh_model)
from eha_control.core.model import EHAParams, ETDIntegrator
from eha_control.core.observer import LoadObserver, ObserverGains, hold_correction_gain

__all__ = ['Controller', 'ControllerConfig', 'LawOutput', 'RefSample']

RefSample = tuple[float, float, float, float]
#: ``eha check``'s perturbation of the feedback filter's state [Pa/s]
FILTER_EPS = 1.0e3


class LawOutput(NamedTuple):
    """Everything the law computed at one sample (for logging and topics)."""

    u: Any  #: valve current of eq. (11) before limiting [A]
    bracket: Any  #: numerator of eq. (11) [Pa/s]
    e1: Any  #: position error [m]
    e2: Any  #: velocity error (the law's meaning) [m/s]
    e3: Any  #: pressure error [Pa]
    x3_star: Any  #: desired load pressure [Pa]
    tau_hat: Any  #: estimated load force at the state [N]
    #: ``feedback_filter``: the low-pass state of K (x - xd) at the sample [Pa/s] (else None)
    feedback: Any = None


@dataclass(frozen=True)
class ControllerConfig:
    """Validated controller configuration (see ``eha_control.params`` for ranges)."""

    model: EHAParams = field(default_factory=EHAParams)
    gains: CascadeGains = field(default_factory=CascadeGains)
    #: 'cascade' (paper's K1..K3), 'poles' (continuous law with the poles of
    #: (s + pole_real)(s^2 + 2 zeta wn s + wn^2)) or 'discrete' (the same flatness
    #: feed-forward, feedback placed on the exact ZOH model at z = e^{sT} of those poles)
    design: str = 'cascade'
    pole_real: float = 0.0
    pole_wn: float = 0.0
    pole_zeta: float = 0.0
    keep_mode: bool = True  #: discrete design: leave the hydraulic pair at its open-loop poles
    observer: bool = True
    observer_gains: ObserverGains = field(default_factory=ObserverGains)
    mL_init: float = 0.0
    sign_mode: str = 'previous'  #: 'previous' (Remark 2) or 'numerator' (exact)
    rate_hz: float = 1000.0
    delay_comp: int = 0  #: samples of transport delay compensated by prediction
    lead_s: float = 0.0  #: extra reference lead beyond the compensated delay [s]
    i_max: float = 0.05  #: current limit [A]
    #: estimate the valve-flow gain theta on line and divide the current by it
    flow_adapt: bool = False
    flow_adapt_rate: float = 1.0  #: forgetting rate of the least squares when excited [1/s]
    flow_adapt_filter: float = 20.0  #: regression filter lambda [rad/s]
    flow_adapt_leak: float = 0.1  #: leakage of theta_hat to 1 without excitation [1/s]
    #: issue 14: 'velocity' (trapezoid of the sampled x2, ``FlowGainEstimator``) or 'position'
    #: (the exact position-increment regression, ``PositionFlowEstimator``)
    flow_adapt_regression: str = 'velocity'
    #: issue 14: feed the observer x3 - kappa x1d'' (``observer.hold_correction_gain``)
    observer_hold_correction: bool = False
    #: issue 14, discrete design: first-order low-pass [rad/s] on the state feedback K (x - xd)
    #: (0: off), so that the feedback is blind to the aliased hydraulic mode above it
    feedback_filter: float = 0.0

    @property
    def dt(self) -> float:
        """The sample period [s]."""
        return 1.0 / self.rate_hz

    @property
    def sigma(self) -> tuple[float, float, float]:
        """Characteristic-polynomial coefficients of the continuous designs."""
        if self.design == 'poles':
            return sigma_from_poles(self.pole_real, self.pole_wn, self.pole_zeta)
        return sigma_from_gains(self.gains)

    @property
    def filter_gain(self) -> float:
        """e^{-w T} of ``feedback_filter`` w; 0.0 when off or not the discrete design."""
        if self.design == 'discrete' and self.feedback_filter > 0.0:
            return math.exp(-self.feedback_filter * self.dt)
        return 0.0

    def discrete_gain(self) -> tuple[float, float, float]:
        """The discrete design's state-feedback gain K (q_fb = -K (x - xd))."""
        phi, gam = zoh_model(self.model, self.dt)
        poles = discrete_poles(self.model, self.dt, self.pole_real, self.keep_mode,
                               self.pole_wn, self.pole_zeta)
        k0, k1, k2 = (float(v) for v in place_discrete(phi, gam, poles))
        return (k0, k1, k2)


def build_law(cfg: ControllerConfig, backend: Backend = SCALAR) -> Callable[..., Any]:
    """The configured design's law kernel (``eha_control.core.laws``) for ``backend``."""
    if cfg.design == 'discrete':
        return discrete_law.build(backend, cfg.model, cfg.discrete_gain(), cfg.dt,
                                  cfg.filter_gain)
    if cfg.design == 'poles':
        return sigma_law.build(backend, cfg.model, cfg.sigma)
    if cfg.design == 'cascade':
        return cascade_law.build(backend, cfg.model, cfg.gains)
    msg = f"design must be 'cascade', 'poles' or 'discrete', got {cfg.design!r}"
    raise ValueError(msg)


@kernel
def exact_sign(law: Callable[..., Any], filtered: bool = False) -> Callable[..., Any]:
    """``law`` with sgn(u) taken from its bracket (the denominator of (11) is positive);
    ``filtered``: a law with the feedback filter's state (``discrete_law``'s
    ``filter_gain``), whose bracket is the filtered one."""

    if filtered:
        def law_exact_filtered(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float,
                               r3: float, bias: Any, amp: Any, _sign_u: Any, fbf: Any
                               ) -> tuple[Any, ...]:
            plus = law(x1, x2, x3, r0, r1, r2, r3, bias, amp, 1.0, fbf)
            minus = law(x1, x2, x3, r0, r1, r2, r3, bias, amp, -1.0, fbf)
            neg = plus[1] < 0.0
            return tuple(sel(neg, m, p) for m, p in zip(minus, plus))

        return law_exact_filtered

    def law_exact(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float, r3: float,
                  bias: Any, amp: Any, _sign_u: Any) -> tuple[Any, ...]:
        plus = law(x1, x2, x3, r0, r1, r2, r3, bias, amp, 1.0)
        minus = law(x1, x2, x3, r0, r1, r2, r3, bias, amp, -1.0)
        neg = plus[1] < 0.0
        return tuple(sel(neg, m, p) for m, p in zip(minus, plus))

    return law_exact


@kernel
def limit_current(i_max: float) -> Callable[..., Any]:
    """``finish(u, theta) -> (u, sgn u)``: u / theta_hat, 0 for a non-finite value, clipped."""

    def finish(u: Any, theta: Any) -> tuple[Any, Any]:
        u = u / theta
        u = sel(isfinite(u), u, 0.0)
        u = sel(u > i_max, i_max, sel(u < -i_max, -i_max, u))
        return u, sel(u < 0.0, -1.0, 1.0)

    return finish


@kernel
def sign_of() -> Callable[..., Any]:
    """``sgn(u)`` with sgn(0) = +1 (Remark 2's previous-sample sign)."""

    def sgn(u: Any) -> Any:
        return sel(u < 0.0, -1.0, 1.0)

    return sgn


class Controller:
    """One sampled controller (or ``n`` of them on arrays, ``backend=VECTOR``).

    Per measured sample, in order: ``observe(y1, y2, y3, accel=x1d''(t_k))``; after the newest
    sample of a message, ``plan(refs)`` with the reference at ``ref_times()``: the currents [A]
    for the ``len(refs)`` samples from ``first_planned()`` on.  ``step(t, y1, y2, y3, ref)`` is
    both for one sample and a one-sample horizon.
    """

    def __init__(self, cfg: ControllerConfig, backend: Backend = SCALAR,
                 n: int | None = None) -> None:
        self.cfg = cfg
        self.dt = cfg.dt
        self.backend = backend
        self._observe = cfg.observer
        self._delay = cfg.delay_comp
        self.n = n
        self.observer = LoadObserver(cfg.model, cfg.observer_gains, self.backend.full(self.n, cfg.mL_init),
                                     cfg.dt, backend)
        law = build_law(cfg, backend)
        #: feedback_filter's e^{-w T} (0.0: no filter, the law has no filter state)
        self._filter = cfg.filter_gain
        self._law = (exact_sign.build(backend, law, bool(self._filter))
                     if cfg.sign_mode == 'numerator' else law)
        self._finish = limit_current.build(backend, cfg.i_max)
        self._sign_of = sign_of.build(backend)
        #: the model's one-sample step, for the prediction (needed with a delay, or with
        #: horizons longer than one sample; built always, it costs nothing unused)
        self._predict_step = ETDIntegrator(cfg.model, self.dt).build(backend)
        if cfg.flow_adapt_regression not in ('velocity', 'position'):
            msg = ("flow_adapt_regression must be 'velocity' or 'position', got "
                   f'{cfg.flow_adapt_regression!r}')
            raise ValueError(msg)
        estimator = (PositionFlowEstimator if cfg.flow_adapt_regression == 'position'
                     else FlowGainEstimator)
        self.flow = (estimator(cfg.model, self.dt, cfg.flow_adapt_rate, cfg.flow_adapt_filter,
                               cfg.flow_adapt_leak, cfg.i_max, backend, n)
                     if cfg.flow_adapt else None)
        #: observer_hold_correction's kappa [Pa s^2/m] (0.0: off)
        self.hold_kappa = (hold_correction_gain(cfg.model, self.dt)
                           if cfg.observer_hold_correction and cfg.observer else 0.0)
        self.reset()


    def reset(self) -> None:
        """Back to the start: no estimate, no commands in flight."""
        self.observer.reset()
        zero = self._zero = self.backend.full(self.n, 0.0)
        self.k = -1  #: index of the newest observed sample
        #: the planned current by sample index: the newest horizon wins from its first sample
        #: on; samples never planned read 0 A (the plant's current before the first command)
        self.plan_memory: dict[int, Any] = {}
        self._batch: list[tuple[int, Any, Any, Any]] = []  #: observed since the last plan
        self.pressures: list[Any] = []  #: the law's desired pressure x3* of the last plan
        self.u_prev: Any = zero  #: the newest current planned
        self._last_sign: Any = self.backend.full(self.n, 1.0)  #: its sign
        self._last_planned = self.cfg.delay_comp - 1  #: its sample (none yet: 0 A before)
        self.mL_hat: Any = self.backend.full(self.n, self.cfg.mL_init)
        self.predicted: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)
        self.theta_hat: Any = self.backend.full(self.n, 1.0)
        self.last_law: tuple[Any, ...] = (self.backend.full(self.n, 0.0),) * 7
        #: feedback_filter: the filter's state by planned sample, the newest plan's samples
        #: (``plan`` starts from the entry for its first sample - 1), and the state of the
        #: newest sample planned (the start when no plan covered that sample)
        self.filter_memory: dict[int, Any] = {}
        self._filter_last: Any = zero
        if self.flow is not None:
            self.flow.reset()

    @property
    def out(self) -> LawOutput:
        """What the law computed at the last sample."""
        return LawOutput(*self.last_law)

    @property
    def x3_star(self) -> Any:
        """The desired load pressure of the last sample [Pa]."""
        return self.last_law[5]

    @property
    def estimator_eps(self) -> tuple[float, ...]:
        """Perturbation sizes of the entries of ``estimator_state`` (for ``eha check``)."""
        return self.flow.STATE_EPS if self.flow is not None else ()

    @property
    def estimator_state(self) -> tuple[float, ...]:
        """The flow-gain estimator's memory (empty without ``flow_adapt``)."""
        return self.flow.state if self.flow is not None else ()

    @estimator_state.setter
    def estimator_state(self, values: tuple[float, ...] | list[float]) -> None:
        if self.flow is not None:
            self.flow.set_state(values)
            flow = self.flow
            self.theta_hat = flow.theta_out if isinstance(flow, PositionFlowEstimator) else flow.theta

    @property
    def filter_eps(self) -> tuple[float, ...]:
        """Perturbation size of the feedback filter's state (for ``eha check``; empty
        without ``feedback_filter``)."""
        return (FILTER_EPS,) if self._filter else ()

    def ref_time(self, t: float) -> float:
        """The time whose reference a one-sample horizon needs for the state sampled at ``t``."""
        return t + self.cfg.delay_comp * self.dt + self.cfg.lead_s

    def first_planned(self) -> int:
        """The first sample ``plan`` plans for: the newest observed one + delay_comp."""
        return self.k + self._delay

    def ref_times(self, n: int) -> list[float]:
        """The times [s] of the references ``plan`` needs for an ``n``-sample horizon."""
        first, dt, lead = self.first_planned(), self.dt, self.cfg.lead_s
        return [(first + i) * dt + lead for i in range(n)]

    @property
    def pending(self) -> list[Any]:
        """The commands in flight: planned for the samples from the next one to observe up
        to the next horizon's first (``delay_comp`` of them)."""
        k, get, zero = self.k + 1, self.plan_memory.get, self._zero
        return [get(k + i, zero) for i in range(self._delay)]

    @pending.setter
    def pending(self, currents: list[Any]) -> None:
        self._put(self.k + 1, list(currents))

    def _put(self, first: int, currents: list[Any]) -> None:
        memory = self.plan_memory
        for i, u in enumerate(currents, first):
            memory[i] = u

    def assume_applied(self, current: float = 0.0) -> None:
        """The plant applied ``current`` instead of the commands sent (e.g. its watchdog held
        0 A while states were lost): what is planned from the next sample on is replaced."""
        full = self.backend.full(self.n, current)
        horizon = max([i for i in self.plan_memory if i >= self.k], default=self.k)
        self._put(self.k, [full] * (horizon - self.k + 1))
        self.u_prev = full
        self._last_planned = -2  # the sign comes from the plan again

    def assume_sign(self, sample: int, sign: float) -> None:
        """The current planned for ``sample`` had the sign ``sign`` (Remark 2's sgn(u) for a
        horizon starting at ``sample + 1``; ``eha check`` fixes it at its linearisation
        point)."""
        self._last_sign, self._last_planned = self.backend.full(self.n, sign), sample

    def carry_over(self, old: Controller) -> None:
        """Continue from ``old`` (a live parameter change): the observer's state, the load
        estimate, the sample count, the plan and the feedback filter's state."""
        self.observer.z, self.observer.primed = old.observer.z, old.observer.primed
        self.u_prev, self.mL_hat, self.k = old.u_prev, old.mL_hat, old.k
        self.plan_memory = old.plan_memory
        if self._filter and old._filter:  # the same quantity (K (x - xd), Pa/s)
            self.filter_memory, self._filter_last = old.filter_memory, old._filter_last
        self._last_planned = -2  # the sign comes from the plan again

    def predict(self, t: float, x1: Any, x2: Any, x3: Any) -> tuple[Any, Any, Any]:
        """The state at the next horizon's first sample under the commands in flight,
        from the newest observed state (the controller's model, the estimates held)."""
        advance, (_, _, mb, ma) = self._predict_step, self.load_models()
        theta, get, zero, k = self.theta_hat, self.plan_memory.get, self._zero, self.k
        for i in range(self._delay):
            x1, x2, x3 = advance(x1, x2, x3, theta * get(k + i, zero), 0.0, mb, ma)
        return (x1, x2, x3)

    def observe(self, y1: Any, y2: Any, y3: Any, k: int | None = None,
                accel: float | None = None) -> None:
        """One measured sample, the next one or sample ``k`` (after samples that never came:
        the estimators step over the gap): the load observer and the flow estimator.

        ``accel``: the reference acceleration x1d'' at the sample's own time t_k (not the
        horizon's lead), for ``observer_hold_correction``: the observer gets
        y3 - kappa x1d''(t_k).  None: no correction for this sample."""
        k = self.k = self.k + 1 if k is None or k <= self.k else k
        if self._observe:
            kappa = self.hold_kappa
            self.mL_hat = self.observer.update(
                y1, y2, y3 - kappa * accel if kappa and accel is not None else y3)
        flow = self.flow
        if flow is not None:  # with the command over [t_{k-1}, t_k)
            self.theta_hat = flow.step(self.plan_memory.get(k - 1, self._zero), y1, y2, y3)
        self._batch.append((k, y1, y2, y3))

    def plan(self, refs: list[RefSample]) -> list[Any]:
        """The currents for ``len(refs)`` samples from ``first_planned()`` on;
        ``refs[i]`` is the reference at ``ref_times(len(refs))[i]``.

        The horizon starts from the state predicted at its first sample: from the one sample
        observed since the last plan, or, when a message brought several, the mean of each
        one's prediction (the position noise of one sample would otherwise steer the whole
        horizon: with 5 samples per message, 8.2 um RMS e1 against 4.6 um averaged)."""
        first = self.k + self._delay
        memory = self.plan_memory
        theta, law, finish = self.theta_hat, self._law, self._finish
        lb, la, mb, ma = self.load_models()
        advance = self._predict_step
        get, zero = memory.get, self._zero
        batch = self._batch
        if len(batch) == 1:  # predict(), written in: over the commands in flight
            k, x1, x2, x3 = batch[0]
            for i in range(k, first):
                x1, x2, x3 = advance(x1, x2, x3, theta * get(i, zero), 0.0, mb, ma)
        else:  # every sample of the message predicted to ``first``, then averaged
            s1 = s2 = s3 = 0.0
            for kj, x1, x2, x3 in batch:
                for i in range(kj, first):
                    x1, x2, x3 = advance(x1, x2, x3, theta * get(i, zero), 0.0, mb, ma)
                s1, s2, s3 = s1 + x1, s2 + x2, s3 + x3
            n = len(batch)
            x1, x2, x3 = s1 / n, s2 / n, s3 / n
        for i in range(batch[0][0] - 1, self.k):
            memory.pop(i, None)  # read for the last time (the next sample reads the k-th)
        batch.clear()
        self.predicted = (x1, x2, x3)
        # Remark 2: the sign of the current planned for the sample before (the newest one
        # planned, when the horizons follow each other sample by sample)
        sign = (self._last_sign if self._last_planned == first - 1
                else self._sign_of(memory.get(first - 1, self._zero)))
        if self._filter:  # the filter's state at first - 1, as the plan before had it
            fbf = self.filter_memory.get(first - 1)
            if fbf is None:
                fbf = self._filter_last
            filt = self.filter_memory = {}
        if len(refs) == 1:  # one sample: no model step after it
            r0, r1, r2, r3 = refs[0]
            if self._filter:
                out = self.last_law = law(x1, x2, x3, r0, r1, r2, r3, lb, la, sign, fbf)
                filt[first] = self._filter_last = out[7]
            else:
                out = self.last_law = law(x1, x2, x3, r0, r1, r2, r3, lb, la, sign)
            u, sign = finish(out[0], theta)
            memory[first] = u
            currents, pressures = [u], [out[5]]
            self.planned_first(out, x1, r0)
        else:
            currents, pressures = [], []
            for r0, r1, r2, r3 in refs:
                if self._filter:  # the filter advances along the planned samples
                    out = self.last_law = law(x1, x2, x3, r0, r1, r2, r3, lb, la, sign, fbf)
                    fbf = filt[first + len(currents)] = out[7]
                else:
                    out = self.last_law = law(x1, x2, x3, r0, r1, r2, r3, lb, la, sign)
                u, sign = finish(out[0], theta)
                if not currents:
                    self.planned_first(out, x1, r0)
                currents.append(u)
                pressures.append(out[5])
                memory[first + len(currents) - 1] = u
                x1, x2, x3 = advance(x1, x2, x3, theta * u, 0.0, mb, ma)
            if self._filter:
                self._filter_last = fbf
        self.pressures = pressures
        self.u_prev = u
        self._last_sign, self._last_planned = sign, first + len(refs) - 1
        return currents

    def load_models(self) -> tuple[Any, Any, Any, Any]:
        """The load tau_L = bias + amp sin(d x) the law and the prediction use: (law bias,
        law amp, model bias, model amp); here the observer's mL_hat in both."""
        return 0.0, self.mL_hat, 0.0, self.mL_hat

    def planned_first(self, out: tuple[Any, ...], x1: Any, r0: float) -> None:
        """Called with the law's output for the first sample of every horizon (a hook for
        controllers with a state that integrates along the plan, see ``baselines``)."""

    def step(self, t: float, y1: Any, y2: Any, y3: Any, ref: RefSample,
             accel: float | None = None) -> Any:
        """``observe`` the sample measured at ``t`` (``accel``: x1d''(t), see ``observe``), then
        ``plan`` one sample: its current."""
        self.observe(y1, y2, y3, accel=accel)
        return self.plan([ref])[0]
