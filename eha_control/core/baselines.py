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
from collections.abc import Callable
from dataclasses import replace
from typing import Any, NamedTuple, Protocol

import numpy as np

from eha_control.core.backend import kernel
from eha_control.core.controller import Controller, ControllerConfig, RefSample
from eha_control.core.laws import pole_pair
from eha_control.core.model import EHAParams, expm, linear_matrix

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

    def step(self, t: float, y1: float, y2: float, y3: float, ref: RefSample,
             accel: float | None = None) -> float: ...

    def ref_time(self, t: float) -> float: ...

    def reset(self) -> None: ...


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


class DOBController(Controller):
    """Near-IO-linearising cascade (11) with the load replaced by a Q-filter DOB estimate.

    ``Controller`` (the configured design's law, the delay compensation, horizons) with the
    load model tau_L = d_hat, a constant over the prediction (tau_L' = 0), in place of the
    observer's mL_hat sin(d x1); no flow-gain estimate."""

    def __init__(self, cfg: ControllerConfig, bandwidth: float) -> None:
        self.dob = DisturbanceObserver(cfg.model, bandwidth, cfg.dt)
        super().__init__(replace(cfg, observer=False, flow_adapt=False))

    def reset(self) -> None:
        """Back to the start: no estimate, no commands in flight."""
        super().reset()
        self.dob.reset()
        self.d_hat = 0.0
        self.mL_hat = math.nan

    def observe(self, y1: float, y2: float, y3: float, k: int | None = None,
                accel: float | None = None) -> None:
        """One measured sample: the disturbance observer."""
        super().observe(y1, y2, y3, k, accel)
        self.d_hat = self.dob.update(y1, y2, y3)

    def load_models(self) -> tuple[float, float, float, float]:
        """The lumped force d_hat, in the law and in the prediction."""
        return self.d_hat, 0.0, self.d_hat, 0.0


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


@kernel
def pid_law(p: EHAParams, g: PIDGains) -> Callable[..., Any]:
    """PID + pressure feedback + velocity/acceleration feed-forward in the laws' signature:
    ``bias`` carries the integral of e1, ``amp`` and ``sign_u`` are unused."""
    m, a_, k, b, alpha, beta = p.m, p.A, p.k, p.b, p.alpha, p.beta
    kq = p.valve_gain * math.sqrt(p.Ps)

    def law(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float, r3: float,
            integral: Any, _amp: Any, _sign_u: Any) -> tuple[Any, ...]:
        x3ff = (m * r2 + b * r1 + k * r0) / a_
        e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3ff
        u_ff = (alpha * r1 + beta * x3ff) / kq
        u = u_ff - g.kp * e1 - g.ki * integral - g.kd * e2 - g.kpf * e3
        return u, u * kq, e1, e2, e3, x3ff, 0.0

    return law


class PIDController(Controller):
    """PID + pressure feedback with velocity and acceleration feed-forward (see module doc):
    ``Controller``'s delay compensation and horizons around ``pid_law``, the prediction with
    no load, the integral frozen over a horizon and advanced once per command."""

    def __init__(self, cfg: ControllerConfig, bandwidth: float, zeta: float) -> None:
        self.gains = pid_gains(cfg.model, bandwidth, zeta, cfg.dt)
        super().__init__(replace(cfg, observer=False, flow_adapt=False, sign_mode='previous',
                                 feedback_filter=0.0))
        self._law = pid_law(cfg.model, self.gains)

    def reset(self) -> None:
        """Back to the start: an empty integral, no commands in flight."""
        super().reset()
        self.integral = 0.0
        self.mL_hat = math.nan

    def load_models(self) -> tuple[float, float, float, float]:
        """The integral of e1 to the law; no load in the prediction."""
        return self.integral, 0.0, 0.0, 0.0

    def planned_first(self, out: tuple[Any, ...], x1: Any, r0: float) -> None:
        """Conditional integration (anti-windup): e1 of the command's first sample, unless
        its current is at the limit."""
        lim = self.cfg.i_max
        if -lim < out[0] < lim:
            self.integral += self.dt * out[2]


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

