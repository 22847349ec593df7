"""Simulated EHA plant: the model with its true load, fine integration and sensor noise.

Pure Python/NumPy (no ROS).  The plant's parameters are its own ``EHAParams`` object, separate
from the controller's model copy, so a mismatch is a matter of configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from eha_control.core.backend import SCALAR
from eha_control.core.model import EHAParams, ETDIntegrator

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

    BLOCK = 1024  #: samples of noise drawn at once (the stream is the same as one by one)

    def __init__(self, cfg: SensorNoiseConfig) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self._sigma = cfg.sigma
        self._block: list[list[float]] = []
        self._i = self.BLOCK

    def measure(self, x1: float, x2: float, x3: float) -> tuple[float, float, float]:
        if not self.cfg.enabled:
            return (x1, x2, x3)
        if self._i >= self.BLOCK:
            self._block = self._rng.standard_normal((self.BLOCK, 3)).tolist()
            self._i = 0
        n = self._block[self._i]
        self._i += 1
        s = self._sigma
        return (x1 + s[0] * n[0], x2 + s[1] * n[1], x3 + s[2] * n[2])


@dataclass(frozen=True)
class PlantConfig:
    params: EHAParams = field(default_factory=EHAParams)
    load: LoadProfile = field(default_factory=LoadProfile)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    rate_hz: float = 1000.0  #: sample rate [Hz]
    max_step: float = 1.0e-4  #: largest integration step [s]
    i_max: float = 0.05  #: valve current limit [A]
    x0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stroke: float = 0.05  #: end stops at +-stroke [m] (0: none)


class Plant:
    """The EHA integrated between samples with the command held (zero-order hold)."""

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.dt = 1.0 / cfg.rate_hz
        self.substeps = max(1, math.ceil(self.dt / cfg.max_step - 1e-9))
        self.h = self.dt / self.substeps
        load = cfg.load
        self._mod_w = 2.0 * math.pi * load.mod_freq_hz if load.case == 2 else 0.0
        self._advance = ETDIntegrator(cfg.params, self.h).build(SCALAR, self.substeps,
                                                                 self._mod_w, cfg.stroke)
        self._load = load
        self._d = cfg.params.d
        self.noise = SensorNoise(cfg.noise)
        self.k = 0  #: sample index
        self.x = cfg.x0
        self.stroke_contacts = 0  #: times the piston reached an end stop
        self.stroke_samples = 0  #: samples that ended at an end stop
        self._at_stop = False

    @property
    def t(self) -> float:
        """Time of the current sample [s]."""
        return self.k * self.dt

    def tau_l(self, t: float, x1: float) -> float:
        """The true load force [N] at time ``t`` and position ``x1``."""
        return self._load.amplitude(t) * math.sin(self._d * x1)

    def measure(self) -> tuple[float, float, float]:
        """The sensors at the current sample (noise drawn once per sample)."""
        return self.noise.measure(*self.x)

    def advance(self, u: float) -> tuple[float, float, float]:
        """Integrate one sample period with current ``u`` [A] (limited to +-i_max)."""
        lim = self.cfg.i_max
        u = lim if u > lim else (-lim if u < -lim else u)
        x = self.x = self._advance(*self.x, u, self.t, 0.0, self._load.mL)
        self.k += 1
        stroke = self.cfg.stroke
        if stroke > 0.0 and (x[0] >= stroke or x[0] <= -stroke):
            if not self._at_stop:
                self.stroke_contacts += 1
            self._at_stop = True
            self.stroke_samples += 1
        else:
            self._at_stop = False
        return x
