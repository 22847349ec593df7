"""Load-torque observer, eq. (18) of Suh & Kim (2020) — pure Python, no ROS.

The load is tau_L = mL sin(d x1) with unknown amplitude mL.  Signs re-derived (the extracted
text lost them):

    mL_hat = z - Ka x1 x2^mu
    z'     = Ka x2^(mu+1) + (mu Ka x2^(mu-1) x1 / m) (-k x1 - b x2 + A x3 - mL_hat sin(d x1))

Differentiating mL_hat along the true plant (mL constant) gives, for the error
mL_tilde = mL - mL_hat,

    mL_tilde' = -(mu Ka x2^(mu-1) x1 sin(d x1) / m) mL_tilde                      (eq. 20)

which decays wherever x1 sin(d x1) > 0, i.e. for 0 < |d x1| < pi (``test_observer.py``
checks this identity at random states).  With mu odd, x2^(mu-1) >= 0, so the sign of the
decay rate never depends on the direction of motion.

Discrete implementation: z is integrated by forward Euler at the sample rate; the estimate
that goes with sample k is taken before z moves on to k + 1.

Issue 14, ``observer_hold_correction``: at 1 kHz the pressure samples are not the continuous
pressure the equation is written for.  Each step of the zero-order-hold command rings the
hydraulic mode, and at the samples that ringing sums to an offset proportional to the
acceleration (``hold_correction_gain``: x3_k - x3(t_k) = kappa x2', kappa = -1.12e4 Pa s^2/m at
914 Hz), which eq. (18) takes for load (+3.6 N of the +3.8 N bias of the 1 kHz design).  The
controller feeds the observer x3_k - kappa x1d''(t_k) (``Controller.observe``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from eha_control.core.backend import SCALAR, Backend, kernel, sin
from eha_control.core.model import EHAParams

__all__ = ['ALIAS_MIN', 'LoadObserver', 'ObserverGains', 'hold_correction_gain',
           'observer_update']

#: ``hold_correction_gain``: no correction when the model's hydraulic mode aliases to below
#: this fraction of the sample rate
ALIAS_MIN = 0.01


@dataclass(frozen=True)
class ObserverGains:
    """Observer gain ``Ka > 0`` and odd exponent ``mu >= 1``."""

    Ka: float = 30000.0
    mu: int = 1


@kernel
def observer_update(p: EHAParams, gains: ObserverGains, dt: float) -> Callable[..., Any]:
    """``update(z, x1, x2, x3) -> (z_next, mL_hat, z_dot)``: the estimate at the measured
    sample, z' of eq. (18) there, and one forward-Euler step over ``dt``."""
    k, b, a_, d, m = p.k, p.b, p.A, p.d, p.m
    ka, mu = gains.Ka, gains.mu

    def update(z: Any, x1: Any, x2: Any, x3: Any) -> tuple[Any, Any, Any]:
        mL_hat = z - ka * x1 * x2**mu
        force = -k * x1 - b * x2 + a_ * x3 - mL_hat * sin(d * x1)
        z_dot = ka * x2 ** (mu + 1) + mu * ka * x2 ** (mu - 1) * x1 / m * force
        return z + dt * z_dot, mL_hat, z_dot

    return update


class LoadObserver:
    """Eq. (18) at the sample rate (floats, or arrays of runs with ``backend=VECTOR``)."""

    def __init__(self, model: EHAParams, gains: ObserverGains, mL0: Any = 0.0,
                 dt: float = 1e-3, backend: Backend = SCALAR) -> None:
        if not gains.Ka > 0.0:
            msg = f'observer gain Ka must be > 0, got {gains.Ka!r}'
            raise ValueError(msg)
        if gains.mu < 1 or gains.mu % 2 != 1:
            msg = f'observer exponent mu must be a positive odd integer, got {gains.mu!r}'
            raise ValueError(msg)
        self.model = model
        self.gains = gains
        self.dt = dt
        self._update = observer_update.build(backend, model, gains, dt)
        self.mL0 = mL0
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next sample sets z so that mL_hat starts at ``mL0``."""
        self.z: Any = self.mL0
        self.primed = False

    def z_dot(self, x1: Any, x2: Any, x3: Any) -> Any:
        """z' of eq. (18) at a measured state with the current z (and so mL_hat)."""
        return self._update(self.z, x1, x2, x3)[2]

    def estimate(self, x1: Any, x2: Any) -> Any:
        """mL_hat = z - Ka x1 x2^mu [N]."""
        return self.z - self.gains.Ka * x1 * x2**self.gains.mu

    def update(self, x1: Any, x2: Any, x3: Any) -> Any:
        """Take one measured sample, return mL_hat at it, and integrate z over ``dt``.

        On the first sample z is set so that mL_hat starts at ``mL0`` whatever the state.
        """
        if not self.primed:
            self.z = self.mL0 + self.gains.Ka * x1 * x2**self.gains.mu
            self.primed = True
        self.z, mL_hat, _ = self._update(self.z, x1, x2, x3)
        return mL_hat


def hold_correction_gain(model: EHAParams, dt: float) -> float:
    """kappa [Pa s^2/m] of the observer's hold-interval correction (issue 14).

    Under a zero-order-hold flow the sampled pressure is not the continuous one: each step of
    the command rings the hydraulic mode, which turns by wp T (~330 deg at 914 Hz) per sample.
    For a flow ramping at q' (what a constant acceleration x2' = q'/alpha needs) the ringing
    sums, at the samples, to a constant offset

        x3_k - x3(t_k) = kappa x2',   kappa = (m/A) (wp T / (2 tan(wp T / 2)) - 1)

    (k = b = beta = 0; -11.3 m/A = -1.12e4 Pa s^2/m for the paper's plant at 1 kHz: the samples
    read the inertial pressure m x2'/A times -10.3).  Eq. (18) integrates A x3 over the
    interval as if the sample were its mean, so it takes kappa A x2' for load: with
    x2' ~ -w^2 x1 and sin(d x1) ~ d x1 that is a load amplitude of -kappa A w^2 / d = +3.6 N.

    Computed from the exact ZOH model of the (x2, x3) pair of the linear part (b and beta
    included): the ramp response x_k = a k + c of x_{k+1} = Phi x_k + Gamma q_k, q_k = k T,
    against the continuous one; kappa = (c3 - c3_cont) T / a2.  With k != 0 the spring force
    k x1 is treated as part of the slow load (k << alpha A).

    0 (no correction) when the model's mode aliases to below ALIAS_MIN of the sample rate
    (|f_mode - n f_s| < 10 Hz at 1 kHz): the offset is quasi-static only for motion well below
    the aliased frequency, and kappa grows without bound as the alias goes to 0.  Also 0 when
    the pair has no sampled equivalent (a singular system).
    """
    import numpy as np

    from eha_control.core.model import expm, linear_matrix

    cycles = model.hydraulic_frequency * dt / (2.0 * math.pi)
    if abs(cycles - round(cycles)) < ALIAS_MIN:
        return 0.0
    lin = linear_matrix(model)[1:, 1:]  # (x2, x3): [[-b/m, A/m], [-alpha, -beta]]
    big = np.zeros((3, 3))
    big[0:2, 0:2] = lin * dt
    big[1, 2] = dt  # the flow enters x3'
    e = expm(big)
    phi, gam = e[0:2, 0:2], e[0:2, 2]
    try:
        a = np.linalg.solve(np.eye(2) - phi, gam * dt)
        c = -np.linalg.solve(np.eye(2) - phi, a)
        a_cont = -np.linalg.solve(lin, np.array([0.0, 1.0]))
        c_cont = np.linalg.solve(lin, a_cont)
    except np.linalg.LinAlgError:
        return 0.0
    if not a[0] != 0.0:
        return 0.0
    return float((c[1] - c_cont[1]) * dt / a[0])
