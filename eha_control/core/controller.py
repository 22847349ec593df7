"""Flatness-based cascade position controller of Suh & Kim (2020) — pure Python, no ROS.

Signs re-derived from the model (the extracted paper lost them) and proven in
``test/test_controller.py`` (closed-loop error dynamics eq. (17) at random states, k, b != 0):

    x3d  = (m x1d'' + b x1d' + k x1d) / A                                   (9)
    e1 = x1 - x1d,  x2* = x1d' - K1 e1,  e2 = x2 - x2*,  e3 = x3 - x3*      (10)
    h    = [(k - b K1 + m K1^2) e1 + (b - m K1 - m K2) e2 + tau_L] / A     (14)
    x3*  = x3d + h
    u    = [alpha x2 + beta x3 - K3 e3 + x3*'] / (gamma kv sqrt(Ps - sgn(u) x3))   (11)

giving  e1' = -K1 e1 + e2,  e2' = -K2 e2 + (A/m) e3,  e3' = -K3 e3.            (17)

x3*' is computed analytically: x1d''' from the reference, x2' from the model with the
estimated load, tau_L' = mL_hat cos(d x1) d x2 (the observer's own model-predicted mL_hat'
is exactly zero, see ``observer.py``).

The same closed loop written as a third-order state feedback on E1 = x1 - x1d,
E2 = x2 - x1d', E3 = x2'(model) - x1d'' has characteristic polynomial
s^3 + s1 s^2 + s2 s + s3 with s1 = K1+K2+K3, s2 = K1K2+K1K3+K2K3, s3 = K1K2K3 (``sigma_law``);
that form also admits complex pole pairs, which the 1 kHz design uses.

Sampled implementation (``Controller``): Remark 2's previous-sample sign of u (or, with
``sign_mode='numerator'``, the exact sign: the denominator is positive, so sgn(u) is the
sign of the bracket); optional compensation of ``delay`` samples of transport delay by
predicting the state with the controller's model over the commands already in flight and
evaluating the law at the time the new command will act (reference lead); current limit;
optionally (``flow_adapt``) an on-line estimate theta_hat of the valve-flow gain (plant's
gamma kv sqrt(Ps - sgn(u) x3) over the model's, see ``flow_adapt.py``): the current of (11)
is divided by theta_hat and the prediction uses the flow theta_hat q_m.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from eha_control.core.flow_adapt import STATE_EPS, FlowGainEstimator
from eha_control.core.model import EHAParams, ETDIntegrator, expm, linear_matrix, orifice_root
from eha_control.core.observer import LoadObserver, ObserverGains

__all__ = [
    'CascadeGains',
    'Controller',
    'ControllerConfig',
    'LawOutput',
    'cascade_law',
    'sigma_from_gains',
    'sigma_from_poles',
    'sigma_law',
]

RefSample = tuple[float, float, float, float]


@dataclass(frozen=True)
class CascadeGains:
    K1: float = 200.0
    K2: float = 3000.0
    K3: float = 10000.0


@dataclass
class LawOutput:
    """Everything the law computed at one sample (for logging and topics)."""

    u: float = 0.0  #: valve current before limiting [A]
    bracket: float = 0.0  #: numerator of eq. (11) [Pa/s]
    e1: float = 0.0  #: position error [m]
    e2: float = 0.0  #: velocity error (cascade form) [m/s]
    e3: float = 0.0  #: pressure error [Pa]
    x3_star: float = 0.0  #: desired load pressure x3* [Pa]
    tau_hat: float = 0.0  #: estimated load force [N]


def sigma_from_gains(g: CascadeGains) -> tuple[float, float, float]:
    """Characteristic-polynomial coefficients of (s + K1)(s + K2)(s + K3)."""
    k1, k2, k3 = g.K1, g.K2, g.K3
    return (k1 + k2 + k3, k1 * k2 + k1 * k3 + k2 * k3, k1 * k2 * k3)


def sigma_from_poles(real: float, wn: float, zeta: float) -> tuple[float, float, float]:
    """Coefficients of (s + real)(s^2 + 2 zeta wn s + wn^2)."""
    a, b = 2.0 * zeta * wn, wn * wn
    return (real + a, real * a + b, real * b)


def cascade_law(
    p: EHAParams,
    g: CascadeGains,
    x1: float,
    x2: float,
    x3: float,
    ref: RefSample,
    mL_hat: float,
    sign_u: float,
    out: LawOutput | None = None,
) -> LawOutput:
    """Eq. (9), (10), (14), (11) literally, for a state, a reference sample and mL_hat."""
    out = out if out is not None else LawOutput()
    r0, r1, r2, r3 = ref
    m, a_, k, b = p.m, p.A, p.k, p.b
    k1, k2, k3 = g.K1, g.K2, g.K3
    s_dx1, c_dx1 = math.sin(p.d * x1), math.cos(p.d * x1)
    tau = mL_hat * s_dx1
    x3d = (m * r2 + b * r1 + k * r0) / a_
    x3d_dot = (m * r3 + b * r2 + k * r1) / a_
    e1 = x1 - r0
    e2 = x2 - (r1 - k1 * e1)
    c1 = k - b * k1 + m * k1 * k1
    c2 = b - m * k1 - m * k2
    x3s = x3d + (c1 * e1 + c2 * e2 + tau) / a_
    e3 = x3 - x3s
    x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
    e1_dot = x2 - r1
    e2_dot = x2_dot - r2 + k1 * e1_dot
    tau_dot = mL_hat * c_dx1 * p.d * x2
    x3s_dot = x3d_dot + (c1 * e1_dot + c2 * e2_dot + tau_dot) / a_
    bracket = p.alpha * x2 + p.beta * x3 - k3 * e3 + x3s_dot
    root = orifice_root(p, x3, sign_u)
    out.u = bracket / (p.valve_gain * root) if root > 0.0 else 0.0
    out.bracket, out.e1, out.e2, out.e3, out.x3_star, out.tau_hat = bracket, e1, e2, e3, x3s, tau
    return out


def sigma_law(
    p: EHAParams,
    sigma: tuple[float, float, float],
    x1: float,
    x2: float,
    x3: float,
    ref: RefSample,
    mL_hat: float,
    sign_u: float,
    out: LawOutput | None = None,
) -> LawOutput:
    """The same law as state feedback on (E1, E2, E3): x1''' = x1d''' - s1 E3 - s2 E2 - s3 E1.

    With sigma = ``sigma_from_gains(g)`` it returns the same current as ``cascade_law``.
    ``e2``/``e3``/``x3_star`` are reported in the cascade's meaning with K1 = 0
    (e2 = x2 - x1d', x3_star = pressure that would give the desired acceleration).
    """
    out = out if out is not None else LawOutput()
    r0, r1, r2, r3 = ref
    m, a_, k, b = p.m, p.A, p.k, p.b
    s1, s2, s3 = sigma
    s_dx1, c_dx1 = math.sin(p.d * x1), math.cos(p.d * x1)
    tau = mL_hat * s_dx1
    x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
    e1, e2, e3 = x1 - r0, x2 - r1, x2_dot - r2
    jerk = r3 - s1 * e3 - s2 * e2 - s3 * e1
    tau_dot = mL_hat * c_dx1 * p.d * x2
    x3_dot = (m * jerk + k * x2 + b * x2_dot + tau_dot) / a_
    bracket = x3_dot + p.alpha * x2 + p.beta * x3
    root = orifice_root(p, x3, sign_u)
    out.u = bracket / (p.valve_gain * root) if root > 0.0 else 0.0
    out.bracket, out.e1, out.e2, out.tau_hat = bracket, e1, e2, tau
    out.x3_star = (m * r2 + k * x1 + b * x2 + tau) / a_
    out.e3 = x3 - out.x3_star
    return out


def zoh_model(p: EHAParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (Phi, Gamma) of x' = L x + [0, 0, 1] q (q = valve flow term)."""
    big = np.zeros((4, 4))
    big[0:3, 0:3] = linear_matrix(p) * dt
    big[2, 3] = dt
    e = expm(big)
    return e[0:3, 0:3], e[0:3, 3]


def place_discrete(phi: np.ndarray, gam: np.ndarray, poles: list[complex]) -> np.ndarray:
    """State-feedback gain K (q = -K x) placing eig(Phi - Gamma K) at ``poles`` (Ackermann)."""
    ctrb = np.column_stack([gam, phi @ gam, phi @ phi @ gam])
    coeffs = np.real(np.poly(poles))
    char = sum(c * np.linalg.matrix_power(phi, 3 - i) for i, c in enumerate(coeffs))
    return np.linalg.solve(ctrb.T, np.array([0.0, 0.0, 1.0])) @ char


def discrete_poles(cfg: ControllerConfig) -> list[complex]:
    """Closed-loop poles of the discrete design: z = e^{-pole_real T} for the rigid body, and
    either the plant model's own hydraulic pair (``keep_mode``: the feedback leaves the 914 Hz
    mode where it is) or z = e^{sT} of the pair (pole_wn, pole_zeta)."""
    dt = cfg.dt
    rigid = complex(math.exp(-cfg.pole_real * dt), 0.0)
    if cfg.keep_mode:
        phi, _ = zoh_model(cfg.model, dt)
        eig = np.linalg.eigvals(phi)
        mode = sorted(eig, key=lambda z: -abs(z.imag))[:2]  # the oscillatory pair
        return [rigid, complex(mode[0]), complex(mode[1])]
    wn, z = cfg.pole_wn, cfg.pole_zeta
    if z < 1.0:
        wd = wn * math.sqrt(1.0 - z * z)
        pair = [complex(-z * wn, wd), complex(-z * wn, -wd)]
    else:
        r = wn * math.sqrt(z * z - 1.0)
        pair = [complex(-z * wn + r, 0.0), complex(-z * wn - r, 0.0)]
    return [rigid] + [complex(np.exp(s * dt)) for s in pair]


def discrete_law(
    p: EHAParams,
    gain: tuple[float, float, float],
    dt: float,
    x1: float,
    x2: float,
    x3: float,
    ref: RefSample,
    mL_hat: float,
    sign_u: float,
    out: LawOutput | None = None,
) -> LawOutput:
    """Flatness feed-forward + discrete state feedback, then the linearising division of (11).

    Desired state from flatness (eq. 9 with the estimated load):
    xd = [x1d, x1d', x3d], x3d = (m x1d'' + b x1d' + k x1d + mL_hat sin(d x1d)) / A.
    Feed-forward valve flow q_d = x3d' + alpha x1d' + beta x3d (the bracket of (11) along the
    reference), averaged over the hold interval (first-order Taylor to t + T/2); feedback
    q_fb = -K (x - xd) with K placed on the exact ZOH model;
    u = q / (gamma kv sqrt(Ps - sgn(u) x3)).
    """
    out = out if out is not None else LawOutput()
    r0, r1, r2, r3 = ref
    m, a_, k, b = p.m, p.A, p.k, p.b
    sd, cd = math.sin(p.d * r0), math.cos(p.d * r0)
    tau_d = mL_hat * sd
    tau_d1 = mL_hat * cd * p.d * r1
    x3d = (m * r2 + b * r1 + k * r0 + tau_d) / a_
    x3d_dot = (m * r3 + b * r2 + k * r1 + tau_d1) / a_
    q_d = x3d_dot + p.alpha * r1 + p.beta * x3d
    # d/dt q_d without the x1d'''' term (not carried by the reference; ~1e-8 of q_d here)
    q_d_dot = p.alpha * r2 + p.beta * x3d_dot
    e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3d
    bracket = q_d + 0.5 * dt * q_d_dot - (gain[0] * e1 + gain[1] * e2 + gain[2] * e3)
    root = orifice_root(p, x3, sign_u)
    out.u = bracket / (p.valve_gain * root) if root > 0.0 else 0.0
    out.bracket, out.e1, out.e2, out.e3, out.x3_star = bracket, e1, e2, e3, x3d
    out.tau_hat = mL_hat * math.sin(p.d * x1)
    return out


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
        return 1.0 / self.rate_hz

    @property
    def sigma(self) -> tuple[float, float, float]:
        if self.design == 'poles':
            return sigma_from_poles(self.pole_real, self.pole_wn, self.pole_zeta)
        return sigma_from_gains(self.gains)


class Controller:
    """One sampled controller: observer + cascade law + delay compensation + current limit.

    Call ``step(t, y1, y2, y3, ref)`` once per sample with the measured state at time ``t``
    and ``ref`` = the reference at ``ref_time(t)``; it returns the current to send [A].
    """

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.dt = cfg.dt
        self.observer = LoadObserver(cfg.model, cfg.observer_gains, cfg.mL_init)
        self._sigma = cfg.sigma
        self._use_sigma = cfg.design == 'poles'
        self._discrete = cfg.design == 'discrete'
        if self._discrete:
            phi, gam = zoh_model(cfg.model, self.dt)
            self.K = tuple(float(v) for v in place_discrete(phi, gam, discrete_poles(cfg)))
            m = cfg.model
            #: ``discrete_law``'s constants, for its copy in ``_discrete_law`` (the hot path)
            self._dl = (m.m, m.A, m.k, m.b, m.d, m.alpha, m.beta, m.Ps, m.valve_gain,
                        0.5 * self.dt, *self.K)
        self._predictor = ETDIntegrator(cfg.model, self.dt) if cfg.delay_comp > 0 else None
        self._d = cfg.model.d
        self.flow = (FlowGainEstimator(cfg.model, self.dt, cfg.flow_adapt_rate,
                                       cfg.flow_adapt_filter, cfg.flow_adapt_leak, cfg.i_max)
                     if cfg.flow_adapt else None)
        self.out = LawOutput()
        self._numerator = cfg.sign_mode == 'numerator'
        self._law_fn = self._discrete_law if self._discrete else self._law
        self.reset()

    def reset(self) -> None:
        self.observer.reset()
        self.u_prev = 0.0
        self.mL_hat = self.cfg.mL_init
        self.pending: deque[float] = deque([0.0] * self.cfg.delay_comp)
        self.predicted = (0.0, 0.0, 0.0)
        self.theta_hat = 1.0
        if self.flow is not None:
            self.flow.reset()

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

    def predict(self, t: float, x1: float, x2: float, x3: float) -> tuple[float, float, float]:
        """State at t + delay_comp*dt under the commands already sent (controller's model)."""
        if self._predictor is None:
            return (x1, x2, x3)
        mL_hat = self.mL_hat
        d = self._d
        theta = self.theta_hat  # flow of the model's current scaled by the estimated gain
        # ETDIntegrator.step with tau_L(t, q1) = mL_hat sin(d q1) written in (same result)
        step = self._predictor.step_sine_load
        for u in self.pending:
            x1, x2, x3 = step(x1, x2, x3, theta * u, mL_hat, d)
        return (x1, x2, x3)

    def step(self, t: float, y1: float, y2: float, y3: float, ref: RefSample) -> float:
        cfg = self.cfg
        flow = self.flow
        if cfg.observer:
            self.mL_hat = self.observer.update(y1, y2, y3, self.dt)
        if flow is not None:
            self.theta_hat = flow.update(y2, y3)
        pred = self._predictor
        if pred is not None and len(self.pending) == 1:  # predict(), one command in flight
            x1, x2, x3 = self.predicted = pred.step_sine_load(
                y1, y2, y3, self.theta_hat * self.pending[0], self.mL_hat, self._d)
        else:
            x1, x2, x3 = self.predicted = self.predict(t, y1, y2, y3)
        law_fn = self._law_fn
        if self._numerator:
            sign_u = 1.0
            law = law_fn(x1, x2, x3, ref, sign_u)
            if law.bracket < 0.0:
                law = law_fn(x1, x2, x3, ref, -1.0)
        else:
            sign_u = -1.0 if self.u_prev < 0.0 else 1.0
            law = law_fn(x1, x2, x3, ref, sign_u)
        u = law.u
        if flow is not None:
            u /= self.theta_hat
            law.u = u
        if not math.isfinite(u):
            u = 0.0
        lim = cfg.i_max
        u = lim if u > lim else (-lim if u < -lim else u)
        self.u_prev = u
        if self._predictor is not None:
            pending = self.pending
            if flow is not None:
                flow.hold(pending[0])
            pending.append(u)
            pending.popleft()
        elif flow is not None:
            flow.hold(u)
        return u

    def _law(self, x1: float, x2: float, x3: float, ref: RefSample, sign_u: float) -> LawOutput:
        p = self.cfg.model
        if self._discrete:
            return self._discrete_law(x1, x2, x3, ref, sign_u)
        if self._use_sigma:
            return sigma_law(p, self._sigma, x1, x2, x3, ref, self.mL_hat, sign_u, self.out)
        return cascade_law(p, self.cfg.gains, x1, x2, x3, ref, self.mL_hat, sign_u, self.out)

    def _discrete_law(self, x1: float, x2: float, x3: float, ref: RefSample, sign_u: float
                      ) -> LawOutput:
        """``discrete_law(model, K, dt, ...)`` operation for operation, with its constants
        looked up once (``self._dl``); ``test_controller_fast.py`` checks they agree to the
        bit, so a change to one and not the other fails."""
        m, a_, k, b, d, alpha, beta, ps, vg, half_dt, g0, g1, g2 = self._dl
        mL_hat = self.mL_hat
        r0, r1, r2, r3 = ref
        sin = math.sin
        sd, cd = sin(d * r0), math.cos(d * r0)
        tau_d = mL_hat * sd
        tau_d1 = mL_hat * cd * d * r1
        x3d = (m * r2 + b * r1 + k * r0 + tau_d) / a_
        x3d_dot = (m * r3 + b * r2 + k * r1 + tau_d1) / a_
        q_d = x3d_dot + alpha * r1 + beta * x3d
        q_d_dot = alpha * r2 + beta * x3d_dot
        e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3d
        bracket = q_d + half_dt * q_d_dot - (g0 * e1 + g1 * e2 + g2 * e3)
        arg = ps - sign_u * x3
        root = math.sqrt(arg) if arg > 0.0 else 0.0
        out = self.out
        out.u = bracket / (vg * root) if root > 0.0 else 0.0
        out.bracket, out.e1, out.e2, out.e3, out.x3_star = bracket, e1, e2, e3, x3d
        out.tau_hat = mL_hat * sin(d * x1)
        return out
