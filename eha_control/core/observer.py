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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from eha_control.core.backend import SCALAR, Backend, kernel, sin
from eha_control.core.model import EHAParams

__all__ = ['LoadObserver', 'ObserverGains', 'observer_update']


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
