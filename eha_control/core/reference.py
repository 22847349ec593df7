"""Position references x1d(t) with exact first three derivatives — pure Python, no ROS.

Every profile returns ``(x1d, x1d', x1d'', x1d''')`` in m, m/s, m/s^2, m/s^3.  The flatness
controller needs x1d''' (the derivative of the desired pressure), so it is analytic here,
never differentiated numerically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

__all__ = ['Constant', 'PaperSine', 'Reference', 'SmoothStep', 'make_reference']

RefSample = tuple[float, float, float, float]


class Reference(Protocol):
    """A C^3 position reference."""

    def sample(self, t: float) -> RefSample:
        """(x1d, x1d', x1d'', x1d''') at time ``t`` [s]."""
        ...


@dataclass(frozen=True)
class PaperSine:
    """x1d = a (1 - e^{-c t}) sin(w t), the paper's section 4 reference (a=0.015, c=10, w=2 pi).

    For t < 0 the reference is 0 (it starts at rest; its derivatives jump at t = 0 except
    x1d itself, as in the paper).
    """

    amplitude: float = 0.015
    frequency_hz: float = 1.0
    rise_rate: float = 10.0

    def sample(self, t: float) -> RefSample:
        if t < 0.0:
            return (0.0, 0.0, 0.0, 0.0)
        a, c, w = self.amplitude, self.rise_rate, 2.0 * math.pi * self.frequency_hz
        ex = math.exp(-c * t)
        g0, g1, g2, g3 = 1.0 - ex, c * ex, -c * c * ex, c * c * c * ex  # (1 - e^{-ct})^(n)
        s, co = math.sin(w * t), math.cos(w * t)
        h0, h1, h2, h3 = s, w * co, -w * w * s, -w * w * w * co  # sin(wt)^(n)
        return (
            a * g0 * h0,
            a * (g1 * h0 + g0 * h1),
            a * (g2 * h0 + 2.0 * g1 * h1 + g0 * h2),
            a * (g3 * h0 + 3.0 * g2 * h1 + 3.0 * g1 * h2 + g0 * h3),
        )


@dataclass(frozen=True)
class SmoothStep:
    """Move from ``start`` to ``start + height`` between ``t0`` and ``t0 + duration``, then hold.

    The transition is the septic smoothstep s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7,
    whose first three derivatives vanish at both ends, so x1d is C^3 everywhere.
    """

    height: float = 0.01
    t0: float = 0.2
    duration: float = 0.3
    start: float = 0.0

    def sample(self, t: float) -> RefSample:
        if t <= self.t0:
            return (self.start, 0.0, 0.0, 0.0)
        if t >= self.t0 + self.duration:
            return (self.start + self.height, 0.0, 0.0, 0.0)
        big_t = self.duration
        tau = (t - self.t0) / big_t
        t2, t3, t4 = tau * tau, tau**3, tau**4
        s0 = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
        s1 = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
        s2 = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
        s3 = tau * (840.0 - 5040.0 * tau + 8400.0 * t2 - 4200.0 * t3)
        h = self.height
        return (
            self.start + h * s0,
            h * s1 / big_t,
            h * s2 / big_t**2,
            h * s3 / big_t**3,
        )


@dataclass(frozen=True)
class Constant:
    """Hold a fixed position."""

    position: float = 0.0

    def sample(self, t: float) -> RefSample:
        return (self.position, 0.0, 0.0, 0.0)


def make_reference(cfg: dict[str, object]) -> Reference:
    """Build the reference selected by the ``eha_reference`` parameters (already validated)."""
    profile = cfg.get('profile', 'sine')
    if profile == 'sine':
        return PaperSine(
            amplitude=float(cfg.get('amplitude', 0.015)),  # type: ignore[arg-type]
            frequency_hz=float(cfg.get('frequency_hz', 1.0)),  # type: ignore[arg-type]
            rise_rate=float(cfg.get('rise_rate', 10.0)),  # type: ignore[arg-type]
        )
    if profile == 'step':
        return SmoothStep(
            height=float(cfg.get('step_height', 0.01)),  # type: ignore[arg-type]
            t0=float(cfg.get('step_time', 0.2)),  # type: ignore[arg-type]
            duration=float(cfg.get('step_duration', 0.3)),  # type: ignore[arg-type]
            start=float(cfg.get('position', 0.0)),  # type: ignore[arg-type]
        )
    if profile == 'constant':
        return Constant(position=float(cfg.get('position', 0.0)))  # type: ignore[arg-type]
    msg = f"eha_reference.profile must be one of 'sine', 'step', 'constant', got {profile!r}"
    raise ValueError(msg)
