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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from eha_control.core.model import EHAParams

__all__ = ['LoadObserver', 'ObserverGains']


@dataclass(frozen=True)
class ObserverGains:
    """Observer gain ``Ka > 0`` and odd exponent ``mu >= 1``."""

    Ka: float = 30000.0
    mu: int = 1


class LoadObserver:
    """Discrete implementation of eq. (18): z integrated by forward Euler at the sample rate."""

    def __init__(self, model: EHAParams, gains: ObserverGains, mL0: float = 0.0) -> None:
        if not gains.Ka > 0.0:
            msg = f'observer gain Ka must be > 0, got {gains.Ka!r}'
            raise ValueError(msg)
        if gains.mu < 1 or gains.mu % 2 != 1:
            msg = f'observer exponent mu must be a positive odd integer, got {gains.mu!r}'
            raise ValueError(msg)
        self.model = model
        self.gains = gains
        #: the constants of ``z_dot``, looked up once (both are frozen dataclasses)
        self._zd = (model.k, model.b, model.A, model.d, model.m, gains.Ka, gains.mu)
        self.mL0 = mL0
        self.z = mL0
        self._primed = False

    def reset(self) -> None:
        self.z = self.mL0
        self._primed = False

    def estimate(self, x1: float, x2: float) -> float:
        """mL_hat = z - Ka x1 x2^mu [N]."""
        return self.z - self.gains.Ka * x1 * x2**self.gains.mu

    def z_dot(self, x1: float, x2: float, x3: float, mL_hat: float) -> float:
        """z' of eq. (18) at a measured state."""
        k, b, a_, d, m, ka, mu = self._zd
        force = -k * x1 - b * x2 + a_ * x3 - mL_hat * math.sin(d * x1)
        return ka * x2 ** (mu + 1) + mu * ka * x2 ** (mu - 1) * x1 / m * force

    def update(self, x1: float, x2: float, x3: float, dt: float) -> float:
        """Take one measured sample, return mL_hat at it, and integrate z over ``dt``.

        On the first sample z is set so that mL_hat starts at ``mL0`` whatever the state.
        """
        ka, mu = self.gains.Ka, self.gains.mu
        if not self._primed:
            self.z = self.mL0 + ka * x1 * x2**mu
            self._primed = True
        mL_hat = self.z - ka * x1 * x2**mu  # estimate(x1, x2), written in
        self.z += dt * self.z_dot(x1, x2, x3, mL_hat)
        return mL_hat
