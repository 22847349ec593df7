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
* the current limit.

The same class runs one loop on floats (the nodes, ``eha sim``) or N loops on NumPy arrays
(``backend=VECTOR``, ``eha robust``): every piece of arithmetic is a ``@kernel``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from eha_control.core.backend import SCALAR, Backend, isfinite, kernel, sel
from eha_control.core.flow_adapt import STATE_EPS, FlowGainEstimator
from eha_control.core.laws import (CascadeGains, cascade_law, discrete_law, discrete_poles,
                                   place_discrete, sigma_from_gains, sigma_from_poles, sigma_law,
                                   zoh_model)
from eha_control.core.model import EHAParams, ETDIntegrator
from eha_control.core.observer import LoadObserver, ObserverGains

__all__ = ['Controller', 'ControllerConfig', 'LawOutput', 'RefSample']

RefSample = tuple[float, float, float, float]


class LawOutput(NamedTuple):
    """Everything the law computed at one sample (for logging and topics)."""

    u: Any  #: valve current of eq. (11) before limiting [A]
    bracket: Any  #: numerator of eq. (11) [Pa/s]
    e1: Any  #: position error [m]
    e2: Any  #: velocity error (the law's meaning) [m/s]
    e3: Any  #: pressure error [Pa]
    x3_star: Any  #: desired load pressure [Pa]
    tau_hat: Any  #: estimated load force at the state [N]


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
        return discrete_law.build(backend, cfg.model, cfg.discrete_gain(), cfg.dt)
    if cfg.design == 'poles':
        return sigma_law.build(backend, cfg.model, cfg.sigma)
    if cfg.design == 'cascade':
        return cascade_law.build(backend, cfg.model, cfg.gains)
    msg = f"design must be 'cascade', 'poles' or 'discrete', got {cfg.design!r}"
    raise ValueError(msg)


@kernel
def exact_sign(law: Callable[..., Any]) -> Callable[..., Any]:
    """``law`` with sgn(u) taken from its bracket (the denominator of (11) is positive)."""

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


class Controller:
    """One sampled controller (or ``n`` of them on arrays, ``backend=VECTOR``).

    Call ``step(t, y1, y2, y3, ref)`` once per sample with the measured state at time ``t``
    and ``ref`` = the reference at ``ref_time(t)``; it returns the current to send [A].
    """

    def __init__(self, cfg: ControllerConfig, backend: Backend = SCALAR,
                 n: int | None = None) -> None:
        self.cfg = cfg
        self.dt = cfg.dt
        self.backend = backend
        self._observe = cfg.observer
        self.n = n
        self.observer = LoadObserver(cfg.model, cfg.observer_gains, self.backend.full(self.n, cfg.mL_init),
                                     cfg.dt, backend)
        law = build_law(cfg, backend)
        self._law = exact_sign.build(backend, law) if cfg.sign_mode == 'numerator' else law
        self._finish = limit_current.build(backend, cfg.i_max)
        self._predict_step = (ETDIntegrator(cfg.model, self.dt).build(backend)
                              if cfg.delay_comp > 0 else None)
        self.flow = (FlowGainEstimator(cfg.model, self.dt, cfg.flow_adapt_rate,
                                       cfg.flow_adapt_filter, cfg.flow_adapt_leak, cfg.i_max,
                                       backend, n)
                     if cfg.flow_adapt else None)
        self.reset()


    def reset(self) -> None:
        """Back to the start: no estimate, no commands in flight."""
        self.observer.reset()
        self.u_prev: Any = self.backend.full(self.n, 0.0)
        self._sign_u: Any = self.backend.full(self.n, 1.0)
        self.mL_hat: Any = self.backend.full(self.n, self.cfg.mL_init)
        self.pending: deque[Any] = deque([self.backend.full(self.n, 0.0)] * self.cfg.delay_comp)
        self.predicted: tuple[Any, Any, Any] = (0.0, 0.0, 0.0)
        self.theta_hat: Any = self.backend.full(self.n, 1.0)
        self.last_law: tuple[Any, ...] = (self.backend.full(self.n, 0.0),) * 7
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
        return STATE_EPS if self.flow is not None else ()

    @property
    def estimator_state(self) -> tuple[float, ...]:
        """The flow-gain estimator's memory (empty without ``flow_adapt``)."""
        return self.flow.state if self.flow is not None else ()

    @estimator_state.setter
    def estimator_state(self, values: tuple[float, ...] | list[float]) -> None:
        if self.flow is not None:
            self.flow.set_state(values)
            self.theta_hat = self.flow.theta

    def ref_time(self, t: float) -> float:
        """The time whose reference sample ``step`` needs for the state sampled at ``t``."""
        return t + self.cfg.delay_comp * self.dt + self.cfg.lead_s

    def assume_applied(self, current: float = 0.0) -> None:
        """The plant applied ``current`` instead of the commands sent (e.g. its watchdog held
        0 A while states were lost): the commands in flight and sgn(u) start from it."""
        self.pending = deque([self.backend.full(self.n, current)] * self.cfg.delay_comp)
        self.u_prev = self.backend.full(self.n, current)
        self._sign_u = self.backend.full(self.n, -1.0 if current < 0.0 else 1.0)

    def carry_over(self, old: Controller) -> None:
        """Continue from ``old`` (a live parameter change): the observer's state, the load
        estimate, the last current and, if the delay is the same, the commands in flight."""
        self.observer.z, self.observer.primed = old.observer.z, old.observer.primed
        self.u_prev, self._sign_u, self.mL_hat = old.u_prev, old._sign_u, old.mL_hat
        if len(self.pending) == len(old.pending):
            self.pending = old.pending

    def predict(self, t: float, x1: Any, x2: Any, x3: Any) -> tuple[Any, Any, Any]:
        """State at t + delay_comp*dt under the commands already sent (controller's model)."""
        advance = self._predict_step
        if advance is None:
            return (x1, x2, x3)
        mL_hat, theta = self.mL_hat, self.theta_hat
        for u in self.pending:
            x1, x2, x3 = advance(x1, x2, x3, theta * u, 0.0, 0.0, mL_hat)
        return (x1, x2, x3)

    def step(self, t: float, y1: Any, y2: Any, y3: Any, ref: RefSample) -> Any:
        """The current for the sample measured at ``t`` (see the class doc)."""
        flow = self.flow
        if self._observe:
            self.mL_hat = self.observer.update(y1, y2, y3)
        if flow is not None:
            self.theta_hat = flow.update(y2, y3)
        x1, x2, x3 = y1, y2, y3
        advance = self._predict_step
        if advance is not None:  # predict(), written in
            mL_hat, theta = self.mL_hat, self.theta_hat
            for u in self.pending:
                x1, x2, x3 = advance(x1, x2, x3, theta * u, 0.0, 0.0, mL_hat)
        self.predicted = (x1, x2, x3)
        r0, r1, r2, r3 = ref
        law = self.last_law = self._law(x1, x2, x3, r0, r1, r2, r3, 0.0, self.mL_hat,
                                        self._sign_u)
        u, self._sign_u = self._finish(law[0], self.theta_hat)
        self.u_prev = u
        pending = self.pending
        if pending:
            if flow is not None:
                flow.u_hold = pending[0]  # the command over the coming interval
            pending.append(u)
            pending.popleft()
        elif flow is not None:
            flow.u_hold = u
        return u
