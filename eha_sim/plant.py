"""Simulated EHA plant: the model with its true load, fine integration and sensor noise.

Pure Python/NumPy (no ROS).  The plant's parameters are its own ``EHAParams`` object, separate
from the controller's model copy, so a mismatch is a matter of configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from eha_control.model import EHAParams, ETDIntegrator

__all__ = ['LoadProfile', 'Plant', 'PlantConfig', 'SensorNoise', 'SensorNoiseConfig']


@dataclass(frozen=True)
class LoadProfile:
    """tau_L = mL(t) sin(d x1); case 1: mL constant, case 2: mL (1 + sin(2 pi f t))."""

    mL: float = 98.0  #: load amplitude [N]
    case: int = 1
    mod_freq_hz: float = 3.0  #: case-2 modulation frequency (paper: sin(6 pi t)) [Hz]

    def amplitude(self, t: float) -> float:
        if self.case == 2:
            return self.mL * (1.0 + math.sin(2.0 * math.pi * self.mod_freq_hz * t))
        return self.mL


@dataclass(frozen=True)
class SensorNoiseConfig:
    """Gaussian sensor noise drawn once per sample (section 4 of the paper).

    sigma = fraction * range: 0.035 % of a 0.1 m position range (35 um) and 0.15 % of a
    10 MPa pressure range (15 kPa).  Velocity is measured directly with its own sigma.
    """

    enabled: bool = True
    seed: int = 0
    position_range: float = 0.1  #: [m]
    pressure_range: float = 1.0e7  #: [Pa]
    position_frac: float = 0.00035
    pressure_frac: float = 0.0015
    velocity_std: float = 0.0  #: [m/s]

    @property
    def sigma(self) -> tuple[float, float, float]:
        return (
            self.position_frac * self.position_range,
            self.velocity_std,
            self.pressure_frac * self.pressure_range,
        )


class SensorNoise:
    """Seeded per-sample noise; one draw of three normals per sample, always in that order."""

    def __init__(self, cfg: SensorNoiseConfig) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self._sigma = cfg.sigma

    def measure(self, x1: float, x2: float, x3: float) -> tuple[float, float, float]:
        if not self.cfg.enabled:
            return (x1, x2, x3)
        n = self._rng.standard_normal(3)
        s = self._sigma
        return (x1 + s[0] * float(n[0]), x2 + s[1] * float(n[1]), x3 + s[2] * float(n[2]))


@dataclass(frozen=True)
class PlantConfig:
    params: EHAParams = field(default_factory=EHAParams)
    load: LoadProfile = field(default_factory=LoadProfile)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    rate_hz: float = 1000.0  #: sample rate [Hz]
    max_step: float = 1.0e-4  #: largest integration step [s]
    i_max: float = 0.05  #: valve current limit [A]
    x0: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Plant:
    """The EHA integrated between samples with the command held (zero-order hold)."""

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.dt = 1.0 / cfg.rate_hz
        self.substeps = max(1, math.ceil(self.dt / cfg.max_step - 1e-9))
        self.h = self.dt / self.substeps
        self._integ = ETDIntegrator(cfg.params, self.h)
        self._load = cfg.load
        self._d = cfg.params.d
        self.noise = SensorNoise(cfg.noise)
        self.k = 0  #: sample index
        self.x = cfg.x0
        self.root_clamped = 0  #: substeps where Ps - sgn(u) x3 <= 0 (orifice root clamped)

    @property
    def t(self) -> float:
        return self.k * self.dt

    def tau_l(self, t: float, x1: float) -> float:
        return self._load.amplitude(t) * math.sin(self._d * x1)

    def measure(self) -> tuple[float, float, float]:
        return self.noise.measure(*self.x)

    def advance(self, u: float) -> tuple[float, float, float]:
        """Integrate one sample period with current ``u`` [A] (limited to +-i_max)."""
        lim = self.cfg.i_max
        u = lim if u > lim else (-lim if u < -lim else u)
        x1, x2, x3 = self.x
        t0, h, step, tau, ps = self.t, self.h, self._integ.step, self.tau_l, self.cfg.params.Ps
        s = -1.0 if u < 0.0 else 1.0
        for i in range(self.substeps):
            x1, x2, x3 = step(t0 + i * h, x1, x2, x3, u, tau)
            if ps - s * x3 <= 0.0:
                self.root_clamped += 1
        self.k += 1
        self.x = (x1, x2, x3)
        return self.x
