"""Baseline position controllers beside the paper's, selected by ``eha_controller.controller``.

Pure Python (no ROS).  Every controller has the interface of
:class:`eha_control.core.controller.Controller`: ``step(t, y1, y2, y3, ref) -> u`` [A],
``ref_time(t)``, ``reset()``, attributes ``dt`` [s] and ``mL_hat`` [N] (``nan`` when the
controller does not estimate the load amplitude), so ``offline.simulate`` and the ROS
controller node can run any of them through :func:`make_controller`.

``flatness_observer``
    The paper's cascade, eq. (9)-(14)-(11), with the load-torque observer eq. (18)
    (``Controller`` exactly as configured).
``flatness``
    The same controller with the observer off: the load is not compensated (mL_hat = mL_init).
``dob``
    The DOB-based controllers the paper cites ([20-23]): the same near-IO-linearising inner
    loop (11) and the same outer loop (cascade gains, poles or the discrete design), but the load enters as a
    *lumped* force d (anything that is not m x1'' + b x1' + k x1 = A x3) estimated by a
    first-order Q-filter disturbance observer of bandwidth ``dob_bandwidth`` = wq [rad/s]::

        d_hat = Q(s) [A x3 - k x1 - b x2 - m s x2],      Q(s) = wq / (s + wq)

    realised without differentiating the velocity: z = Q (F + m wq x2), d_hat = z - m wq x2,
    F = A x3 - k x1 - b x2, with the filter state discretised exactly for a held input
    (z_{k+1} = a z_k + (1 - a)(F_k + m wq x2_k), a = e^{-wq T}; stable for every wq).
    Like the paper's observer, the model-predicted d_hat' is zero, so the x3*' term of (11)
    uses tau' = 0.  The trade-off the paper names: a low wq misses a load that moves faster
    than wq; a high wq passes the pressure-sensor noise (and any model error) into x3*.
``pid``
    A linear PID on the position error with pressure feedback, velocity and acceleration
    feed-forward -- the industrial servo-hydraulic loop::

        u = (alpha x1d' + beta x3ff) / Kq                    velocity (+ leakage) feed-forward
            - kpf (x3 - x3ff)                                pressure feedback, x3ff = (m x1d'' + b x1d' + k x1d) / A
            - kp e1 - ki sum(e1) T - kd (x2 - x1d')          PID on e1 = x1 - x1d (D on measured velocity)

    (``kpf x3ff`` is the acceleration feed-forward: it removes the pressure feedback's
    opposition to the pressure the reference acceleration needs).  No load model, no
    orifice-root compensation: Kq = gamma kv sqrt(Ps) is the flow gain linearised at x3 = 0.

    Tuning rule (documented, reproducible, rate-aware): linearise at x3 = 0, sgn(u) = +1;
    sample the model exactly with a zero-order hold at the controller rate; place the four
    closed-loop poles of (e1, e2, x3 - x3ff, integral) exactly (pole placement on the sampled
    model) at z = e^{sT} of

        (s + w)^2 (s^2 + 2 zeta wh s + wh^2),   w = pid_bandwidth, zeta = pid_zeta,
        wh = sqrt(alpha A / m + k / m) (the hydraulic mode keeps its frequency and is damped).

    At 50 kHz this is the continuous pole placement; at 1 kHz it stays exact for the sampled
    model.  The integrator is frozen while the command is at the current limit (anti-windup).

All three baselines use the same transport-delay compensation as ``Controller``: with
``delay_comp`` = n they predict the state n samples ahead with the controller's model over the
commands already in flight and evaluate the law for the time the new command acts.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, NamedTuple, Protocol

import numpy as np

from eha_control.core.backend import SCALAR
from eha_control.core.controller import (Controller, ControllerConfig, RefSample, build_law,
                                         exact_sign)
from eha_control.core.laws import pole_pair
from eha_control.core.model import EHAParams, ETDIntegrator, expm, linear_matrix

__all__ = [
    'CONTROLLERS',
    'DOBController',
    'DisturbanceObserver',
    'PIDController',
    'PIDGains',
    'SampledController',
    'make_controller',
    'pid_gains',
    'pid_target_poles',
]

#: values of ``eha_controller.controller``
CONTROLLERS = ('flatness_observer', 'flatness', 'dob', 'pid')


class SampledController(Protocol):
    """What ``offline.simulate`` and the controller node need from a controller."""

    dt: float
    mL_hat: float

    def step(self, t: float, y1: float, y2: float, y3: float, ref: RefSample) -> float: ...

    def ref_time(self, t: float) -> float: ...

    def reset(self) -> None: ...


# --------------------------------------------------------------------------- shared pieces
class _Predicting:
    """Delay compensation and current limit shared by the baselines (as in ``Controller``)."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.dt = cfg.dt
        self._predictor = (ETDIntegrator(cfg.model, self.dt).build(SCALAR)
                           if cfg.delay_comp > 0 else None)
        self.u_prev = 0.0
        self.pending: deque[float] = deque([0.0] * cfg.delay_comp)
        self.predicted = (0.0, 0.0, 0.0)

    def _reset_common(self) -> None:
        self.u_prev = 0.0
        self.pending = deque([0.0] * self.cfg.delay_comp)
        self.predicted = (0.0, 0.0, 0.0)

    def ref_time(self, t: float) -> float:
        """The time whose reference sample ``step`` needs for the state sampled at ``t``."""
        return t + self.cfg.delay_comp * self.dt + self.cfg.lead_s

    def _predict(self, x1: float, x2: float, x3: float, tau: float
                 ) -> tuple[float, float, float]:
        """The state ``delay_comp`` samples ahead with a constant load force ``tau``."""
        if self._predictor is None:
            return (x1, x2, x3)
        for u in self.pending:
            x1, x2, x3 = self._predictor(x1, x2, x3, u, 0.0, tau, 0.0)
        return (x1, x2, x3)

    def _finish(self, u: float) -> float:
        if not math.isfinite(u):
            u = 0.0
        lim = self.cfg.i_max
        u = lim if u > lim else (-lim if u < -lim else u)
        self.u_prev = u
        if self._predictor is not None:
            self.pending.append(u)
            self.pending.popleft()
        return u


# --------------------------------------------------------------------------- DOB
class DisturbanceObserver:
    """First-order Q-filter DOB of the lumped force d in m x2' = A x3 - k x1 - b x2 - d."""

    def __init__(self, model: EHAParams, bandwidth: float, dt: float) -> None:
        if not bandwidth > 0.0:
            msg = f'DOB bandwidth must be > 0 rad/s, got {bandwidth!r}'
            raise ValueError(msg)
        self.model = model
        self.wq = bandwidth
        self.a = math.exp(-bandwidth * dt)
        self.z = 0.0
        self._primed = False

    def reset(self) -> None:
        self.z = 0.0
        self._primed = False

    def update(self, x1: float, x2: float, x3: float) -> float:
        """Take one measured sample, return d_hat at it [N], advance the filter one sample."""
        p = self.model
        mw = p.m * self.wq
        if not self._primed:  # start from d_hat = 0
            self.z = mw * x2
            self._primed = True
        d_hat = self.z - mw * x2
        force = p.A * x3 - p.k * x1 - p.b * x2
        self.z = self.a * self.z + (1.0 - self.a) * (force + mw * x2)
        return d_hat


class DOBController(_Predicting):
    """Near-IO-linearising cascade (11) with the load replaced by a Q-filter DOB estimate.

    The configured design's law (``Controller``'s own) with the load model tau_L = d_hat, a
    constant over the prediction (tau_L' = 0)."""

    def __init__(self, cfg: ControllerConfig, bandwidth: float) -> None:
        super().__init__(cfg)
        self.dob = DisturbanceObserver(cfg.model, bandwidth, self.dt)
        law = build_law(cfg)
        self._law = exact_sign(law) if cfg.sign_mode == 'numerator' else law
        self.reset()

    def reset(self) -> None:
        """Back to the start: no estimate, no commands in flight."""
        self.dob.reset()
        self._reset_common()
        self.d_hat = 0.0
        self.mL_hat = math.nan

    def step(self, t: float, y1: float, y2: float, y3: float, ref: RefSample) -> float:
        """The current for the sample measured at ``t``."""
        d_hat = self.d_hat = self.dob.update(y1, y2, y3)
        x1, x2, x3 = self.predicted = self._predict(y1, y2, y3, d_hat)
        r0, r1, r2, r3 = ref
        u = self._law(x1, x2, x3, r0, r1, r2, r3, d_hat, 0.0,
                      -1.0 if self.u_prev < 0.0 else 1.0)[0]
        return self._finish(u)


# --------------------------------------------------------------------------- PID
class PIDGains(NamedTuple):
    """Gains of the PID + pressure feedback (u = ... - kp e1 - ki sum(e1) T - kd e2 - kpf e3)."""

    kp: float  #: [A/m]
    ki: float  #: [A/(m s)]
    kd: float  #: [A s/m]
    kpf: float  #: pressure feedback [A/Pa]


def _pid_sampled(p: EHAParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH model of (e1, e2, e3, integral of e1) with input u (linearised at x3 = 0)."""
    kq = p.valve_gain * math.sqrt(p.Ps)
    big = np.zeros((4, 4))
    big[0:3, 0:3] = linear_matrix(p) * dt
    big[2, 3] = kq * dt
    e = expm(big)
    phi = np.zeros((4, 4))
    phi[0:3, 0:3] = e[0:3, 0:3]
    phi[3, 0] = dt  # sum(e1) T, forward (the sum at k excludes e1_k)
    phi[3, 3] = 1.0
    gam = np.zeros(4)
    gam[0:3] = e[0:3, 3]
    return phi, gam


def pid_target_poles(p: EHAParams, bandwidth: float, zeta: float, dt: float) -> list[complex]:
    """z = e^{sT} of (s + w)^2 (s^2 + 2 zeta wh s + wh^2)."""
    s = [complex(-bandwidth, 0.0)] * 2 + pole_pair(p.hydraulic_frequency, zeta)
    return [complex(np.exp(si * dt)) for si in s]


def pid_gains(p: EHAParams, bandwidth: float, zeta: float, dt: float) -> PIDGains:
    """The tuning rule: exact pole placement on the sampled linearised model (Ackermann).

    The states are scaled to comparable magnitudes first (e2 ~ wh e1, e3 ~ m wh^2 e1 / A,
    integral ~ e1 / wh) so the controllability matrix is well conditioned.
    """
    phi, gam = _pid_sampled(p, dt)
    wh = p.hydraulic_frequency
    scale = np.array([1.0, wh, p.m * wh * wh / p.A, 1.0 / wh])
    phis = phi * scale[None, :] / scale[:, None]
    gams = gam / scale
    ctrb = np.column_stack([np.linalg.matrix_power(phis, i) @ gams for i in range(4)])
    coeffs = np.real(np.poly(pid_target_poles(p, bandwidth, zeta, dt)))
    char = sum(c * np.linalg.matrix_power(phis, 4 - i) for i, c in enumerate(coeffs))
    ks = np.linalg.solve(ctrb.T, np.array([0.0, 0.0, 0.0, 1.0])) @ char
    k = ks / scale  # gain on the unscaled state: u = -k . (e1, e2, e3, integral)
    return PIDGains(float(k[0]), float(k[3]), float(k[1]), float(k[2]))


class PIDController(_Predicting):
    """PID + pressure feedback with velocity and acceleration feed-forward (see module doc)."""

    def __init__(self, cfg: ControllerConfig, bandwidth: float, zeta: float) -> None:
        super().__init__(cfg)
        self.gains = pid_gains(cfg.model, bandwidth, zeta, self.dt)
        p = cfg.model
        self.kq = p.valve_gain * math.sqrt(p.Ps)
        self.reset()

    def reset(self) -> None:
        self._reset_common()
        self.integral = 0.0
        self.mL_hat = math.nan

    def step(self, t: float, y1: float, y2: float, y3: float, ref: RefSample) -> float:
        cfg, p, g = self.cfg, self.cfg.model, self.gains
        x1, x2, x3 = self.predicted = self._predict(y1, y2, y3, 0.0)
        r0, r1, r2, _ = ref
        x3ff = (p.m * r2 + p.b * r1 + p.k * r0) / p.A
        e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3ff
        u_ff = (p.alpha * r1 + p.beta * x3ff) / self.kq
        u = u_ff - g.kp * e1 - g.ki * self.integral - g.kd * e2 - g.kpf * e3
        lim = cfg.i_max
        if -lim < u < lim:  # conditional integration (anti-windup)
            self.integral += self.dt * e1
        return self._finish(u)


# --------------------------------------------------------------------------- factory
def make_controller(cfg_values: dict[str, Any]) -> SampledController:
    """The controller selected by validated ``eha_controller`` parameters.

    Parameters absent from ``cfg_values`` take their schema defaults.
    """
    from eha_control.params import SCHEMA, controller_config

    specs = SCHEMA['eha_controller']
    values = {n: s.default for n, s in specs.items()}
    values.update(cfg_values)
    cfg = controller_config(values)
    kind = values['controller']
    if kind == 'flatness_observer':
        return Controller(cfg)
    if kind == 'flatness':
        from dataclasses import replace

        return Controller(replace(cfg, observer=False))
    if kind == 'dob':
        return DOBController(cfg, float(values['dob_bandwidth']))
    if kind == 'pid':
        return PIDController(cfg, float(values['pid_bandwidth']), float(values['pid_zeta']))
    msg = f'eha_controller.controller must be one of {", ".join(CONTROLLERS)}, got {kind!r}'
    raise ValueError(msg)

