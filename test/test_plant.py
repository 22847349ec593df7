"""The plant's sample equals its substeps; block noise equals per-sample draws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eha_control.core.backend import SCALAR
from eha_control.core.model import EHAParams, ETDIntegrator
from eha_sim.plant import LoadProfile, Plant, PlantConfig, SensorNoise, SensorNoiseConfig


@pytest.mark.parametrize('case', [1, 2])
def test_advance_equals_the_plain_etd_step(case: int) -> None:
    p = EHAParams(k=2e4, b=60.0)
    cfg = PlantConfig(params=p, load=LoadProfile(80.0, case, 3.0), x0=(0.004, 0.03, 1e5))
    plant = Plant(cfg)
    integ = ETDIntegrator(p, plant.h)
    x = cfg.x0
    rng = np.random.default_rng(3)
    for k in range(50):
        u = float(rng.uniform(-0.02, 0.02))
        got = plant.advance(u)
        for i in range(plant.substeps):
            t = k * plant.dt + i * plant.h
            if case == 1:
                x = integ.step(*x, u, 0.0, 80.0)
            else:  # the load at the start and the end of the step differ: a step over [t, t+h]
                step = integ.build(SCALAR, 1, 2.0 * math.pi * 3.0)
                x = step(*x, u, t, 0.0, 80.0)
        assert got == x  # bit for bit


def test_current_is_limited() -> None:
    a, b = Plant(PlantConfig()), Plant(PlantConfig())
    assert a.advance(1.0) == b.advance(PlantConfig().i_max)


def test_block_noise_is_the_per_sample_stream() -> None:
    cfg = SensorNoiseConfig(seed=11, velocity_std=1e-3)
    noise = SensorNoise(cfg)
    rng = np.random.default_rng(11)
    s = cfg.sigma
    for _ in range(3 * SensorNoise.BLOCK + 5):
        n = rng.standard_normal(3)
        want = (s[0] * float(n[0]), 1.0 + s[1] * float(n[1]), s[2] * float(n[2]))
        assert noise.measure(0.0, 1.0, 0.0) == want


def test_noise_off_is_exact() -> None:
    noise = SensorNoise(SensorNoiseConfig(enabled=False))
    assert noise.measure(1.0, 2.0, 3.0) == (1.0, 2.0, 3.0)
    assert math.isfinite(Plant(PlantConfig()).advance(0.0)[0])
