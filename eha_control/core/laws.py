"""The control laws of Suh & Kim (2020), written once for floats and arrays — no ROS.

Signs re-derived from the model (the extracted paper lost them) and proven in
``test/test_controller.py`` (closed-loop error dynamics eq. (17) at random states, k, b != 0):

    x3d  = (m x1d'' + b x1d' + k x1d) / A                                   (9)
    e1 = x1 - x1d,  x2* = x1d' - K1 e1,  e2 = x2 - x2*,  e3 = x3 - x3*      (10)
    h    = [(k - b K1 + m K1^2) e1 + (b - m K1 - m K2) e2 + tau_L] / A     (14)
    x3*  = x3d + h
    u    = [alpha x2 + beta x3 - K3 e3 + x3*'] / (gamma kv sqrt(Ps - sgn(u) x3))   (11)

giving  e1' = -K1 e1 + e2,  e2' = -K2 e2 + (A/m) e3,  e3' = -K3 e3.            (17)

x3*' is computed analytically: x1d''' from the reference, x2' from the model with the
estimated load, tau_L' from the load model (the observer's own model-predicted mL_hat' is
exactly zero, see ``observer.py``).

The same closed loop written as a third-order state feedback on E1 = x1 - x1d,
E2 = x2 - x1d', E3 = x2'(model) - x1d'' has characteristic polynomial
s^3 + s1 s^2 + s2 s + s3 with s1 = K1+K2+K3, s2 = K1K2+K1K3+K2K3, s3 = K1K2K3 (``sigma_law``);
that form also admits complex pole pairs.  ``discrete_law`` keeps the flatness feed-forward and
places the feedback on the exact ZOH model (the 1 kHz design).

Every law is a ``@kernel`` factory (``eha_control.core.backend``): constants bound once, then
``law(x1, x2, x3, r0, r1, r2, r3, bias, amp, sign_u) -> (u, bracket, e1, e2, e3, x3_star,
tau_hat)`` with the load model tau_L = bias + amp sin(d x1) (the paper's observer: bias = 0,
amp = mL_hat; a lumped disturbance observer: bias = d_hat, amp = 0) and ``r0..r3`` the
reference x1d and its first three derivatives.  ``discrete_law`` with a ``filter_gain``
(issue 14's ``feedback_filter``) takes the low-pass state of its feedback as an eleventh
argument and returns the new one as an eighth value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from eha_control.core.backend import cos, isfinite, kernel, sel, sin, sqrt
from eha_control.core.model import EHAParams, expm, linear_matrix

__all__ = [
    'CascadeGains',
    'LAW_FIELDS',
    'cascade_law',
    'discrete_law',
    'discrete_poles',
    'place_discrete',
    'pole_pair',
    'sigma_from_gains',
    'sigma_from_poles',
    'sigma_law',
    'zoh_model',
]

#: what every law returns, in order
LAW_FIELDS = ('u', 'bracket', 'e1', 'e2', 'e3', 'x3_star', 'tau_hat')


@dataclass(frozen=True)
class CascadeGains:
    """The paper's gains [1/s]."""

    K1: float = 200.0
    K2: float = 3000.0
    K3: float = 10000.0


def sigma_from_gains(g: CascadeGains) -> tuple[float, float, float]:
    """Characteristic-polynomial coefficients of (s + K1)(s + K2)(s + K3)."""
    k1, k2, k3 = g.K1, g.K2, g.K3
    return (k1 + k2 + k3, k1 * k2 + k1 * k3 + k2 * k3, k1 * k2 * k3)


def sigma_from_poles(real: float, wn: float, zeta: float) -> tuple[float, float, float]:
    """Coefficients of (s + real)(s^2 + 2 zeta wn s + wn^2)."""
    a, b = 2.0 * zeta * wn, wn * wn
    return (real + a, real * a + b, real * b)


@kernel
def cascade_law(p: EHAParams, gains: CascadeGains) -> Callable[..., Any]:
    """Eq. (9), (10), (14), (11) literally (the paper's cascade)."""
    m, a_, k, b, d = p.m, p.A, p.k, p.b, p.d
    alpha, beta, ps, vg = p.alpha, p.beta, p.Ps, p.valve_gain
    k1, k3 = gains.K1, gains.K3
    c1 = k - b * k1 + m * k1 * k1
    c2 = b - m * k1 - m * gains.K2

    def law(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float, r3: float, bias: Any,
            amp: Any, sign_u: Any) -> tuple[Any, ...]:
        sx = sin(d * x1)
        tau = bias + amp * sx
        x3d = (m * r2 + b * r1 + k * r0) / a_
        x3d_dot = (m * r3 + b * r2 + k * r1) / a_
        e1 = x1 - r0
        e2 = x2 - (r1 - k1 * e1)
        x3s = x3d + (c1 * e1 + c2 * e2 + tau) / a_
        e3 = x3 - x3s
        x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
        e1_dot = x2 - r1
        e2_dot = x2_dot - r2 + k1 * e1_dot
        tau_dot = amp * cos(d * x1) * d * x2
        x3s_dot = x3d_dot + (c1 * e1_dot + c2 * e2_dot + tau_dot) / a_
        bracket = alpha * x2 + beta * x3 - k3 * e3 + x3s_dot
        arg = ps - sign_u * x3
        root = sel(arg > 0.0, sqrt(arg), 0.0)
        u = sel(root > 0.0, bracket / (vg * root), 0.0)
        return u, bracket, e1, e2, e3, x3s, tau

    return law


@kernel
def sigma_law(p: EHAParams, sigma: tuple[float, float, float]) -> Callable[..., Any]:
    """The cascade as state feedback on (E1, E2, E3): x1''' = x1d''' - s1 E3 - s2 E2 - s3 E1.

    With sigma = ``sigma_from_gains(g)`` it returns the same current as ``cascade_law``.
    ``e2``/``e3``/``x3_star`` are reported in the cascade's meaning with K1 = 0
    (e2 = x2 - x1d', x3_star = pressure that would give the desired acceleration).
    """
    m, a_, k, b, d = p.m, p.A, p.k, p.b, p.d
    alpha, beta, ps, vg = p.alpha, p.beta, p.Ps, p.valve_gain
    s1, s2, s3 = sigma

    def law(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float, r3: float, bias: Any,
            amp: Any, sign_u: Any) -> tuple[Any, ...]:
        tau = bias + amp * sin(d * x1)
        x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
        e1, e2, e3 = x1 - r0, x2 - r1, x2_dot - r2
        jerk = r3 - s1 * e3 - s2 * e2 - s3 * e1
        tau_dot = amp * cos(d * x1) * d * x2
        x3_dot = (m * jerk + k * x2 + b * x2_dot + tau_dot) / a_
        bracket = x3_dot + alpha * x2 + beta * x3
        arg = ps - sign_u * x3
        root = sel(arg > 0.0, sqrt(arg), 0.0)
        u = sel(root > 0.0, bracket / (vg * root), 0.0)
        x3_star = (m * r2 + k * x1 + b * x2 + tau) / a_
        return u, bracket, e1, e2, x3 - x3_star, x3_star, tau

    return law


@kernel
def discrete_law(p: EHAParams, gain: tuple[float, float, float], dt: float,
                 filter_gain: float = 0.0) -> Callable[..., Any]:
    """Flatness feed-forward + discrete state feedback, then the linearising division of (11).

    Desired state from flatness (eq. 9 with the load model along the reference):
    xd = [x1d, x1d', x3d], x3d = (m x1d'' + b x1d' + k x1d + tau_L(x1d)) / A.
    Feed-forward valve flow q_d = x3d' + alpha x1d' + beta x3d (the bracket of (11) along the
    reference), averaged over the hold interval (first-order Taylor to t + T/2); feedback
    q_fb = -K (x - xd) with K placed on the exact ZOH model (``place_discrete``);
    u = q / (gamma kv sqrt(Ps - sgn(u) x3)).  The x1d'''' term of q_d' is not carried by the
    reference (~1e-8 of q_d here) and is left out.

    ``filter_gain`` g = e^{-w T} > 0 (issue 14, ``feedback_filter`` w): the state feedback
    fb = K (x - xd) goes through a first-order low-pass, fbf = g fbf_prev + (1 - g) fb, and the
    bracket carries fbf in its place.  The law then takes the filter's state at the sample
    before as an eleventh argument and returns the new one as an eighth value (fb does not
    depend on sgn(u), so both signs of ``exact_sign`` filter the same fb).  Why: K x is
    proportional to alpha x1 + x3, which is free of the *model's* hydraulic mode for any m but
    not of the mode of a plant with another alpha; there (1 - alpha/alpha_p) x3_ring is
    delayed pressure feedback on the plant's mode, with the phase of a prediction through the
    wrong mode, and at alpha x0.7 with 6 samples of prediction it undamped the mode (aliased
    to 235 Hz).  Blind above ~100 Hz of aliased frequency, the feedback cannot; the cost is
    w_rigid / w = 2 deg of phase at the 20 rad/s rigid-body pole.
    """
    m, a_, k, b, d = p.m, p.A, p.k, p.b, p.d
    alpha, beta, ps, vg = p.alpha, p.beta, p.Ps, p.valve_gain
    half_dt = 0.5 * dt
    g0, g1, g2 = gain
    lpg = filter_gain

    if lpg:
        def law_filtered(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float,
                         r3: float, bias: Any, amp: Any, sign_u: Any, fbf: Any
                         ) -> tuple[Any, ...]:
            tau_d = bias + amp * sin(d * r0)
            tau_d1 = amp * cos(d * r0) * d * r1
            x3d = (m * r2 + b * r1 + k * r0 + tau_d) / a_
            x3d_dot = (m * r3 + b * r2 + k * r1 + tau_d1) / a_
            q_d = x3d_dot + alpha * r1 + beta * x3d
            q_d_dot = alpha * r2 + beta * x3d_dot
            e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3d
            fb = g0 * e1 + g1 * e2 + g2 * e3
            fbf = fb + lpg * (fbf - fb)  # g fbf_prev + (1 - g) fb
            bracket = q_d + half_dt * q_d_dot - fbf
            arg = ps - sign_u * x3
            root = sel(arg > 0.0, sqrt(arg), 0.0)
            u = sel(root > 0.0, bracket / (vg * root), 0.0)
            # a non-finite state (a diverged sample) must not stay in the filter for good
            fbf = sel(isfinite(fbf), fbf, 0.0)
            return u, bracket, e1, e2, e3, x3d, bias + amp * sin(d * x1), fbf

        return law_filtered

    def law(x1: Any, x2: Any, x3: Any, r0: float, r1: float, r2: float, r3: float, bias: Any,
            amp: Any, sign_u: Any) -> tuple[Any, ...]:
        tau_d = bias + amp * sin(d * r0)
        tau_d1 = amp * cos(d * r0) * d * r1
        x3d = (m * r2 + b * r1 + k * r0 + tau_d) / a_
        x3d_dot = (m * r3 + b * r2 + k * r1 + tau_d1) / a_
        q_d = x3d_dot + alpha * r1 + beta * x3d
        q_d_dot = alpha * r2 + beta * x3d_dot
        e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3d
        bracket = q_d + half_dt * q_d_dot - (g0 * e1 + g1 * e2 + g2 * e3)
        arg = ps - sign_u * x3
        root = sel(arg > 0.0, sqrt(arg), 0.0)
        u = sel(root > 0.0, bracket / (vg * root), 0.0)
        return u, bracket, e1, e2, e3, x3d, bias + amp * sin(d * x1)

    return law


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


def discrete_poles(model: EHAParams, dt: float, pole_real: float, keep_mode: bool,
                   pole_wn: float, pole_zeta: float) -> list[complex]:
    """Closed-loop poles of the discrete design: z = e^{-pole_real T} for the rigid body, and
    either the model's own hydraulic pair (``keep_mode``: the feedback leaves the 914 Hz mode
    where it is) or z = e^{sT} of the pair (pole_wn, pole_zeta)."""
    rigid = complex(math.exp(-pole_real * dt), 0.0)
    if keep_mode:
        phi, _ = zoh_model(model, dt)
        eig = np.linalg.eigvals(phi)
        mode = sorted(eig, key=lambda z: -abs(z.imag))[:2]  # the oscillatory pair
        return [rigid, complex(mode[0]), complex(mode[1])]
    return [rigid] + [complex(np.exp(s * dt)) for s in pole_pair(pole_wn, pole_zeta)]


def pole_pair(wn: float, zeta: float) -> list[complex]:
    """The roots of s^2 + 2 zeta wn s + wn^2 (a complex pair, or two real poles for zeta >= 1)."""
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        return [complex(-zeta * wn, wd), complex(-zeta * wn, -wd)]
    r = wn * math.sqrt(zeta * zeta - 1.0)
    return [complex(-zeta * wn + r, 0.0), complex(-zeta * wn - r, 0.0)]
