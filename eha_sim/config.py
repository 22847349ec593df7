"""Validated ``eha_sim`` parameter values into the plant's ``PlantConfig``."""

from __future__ import annotations

from typing import Any

from eha_control.params.configs import model_from
from eha_sim.plant import LoadProfile, PlantConfig, SensorNoiseConfig

__all__ = ['plant_config']


def plant_config(values: dict[str, Any]) -> PlantConfig:
    """``PlantConfig`` from validated ``eha_sim`` parameters."""
    return PlantConfig(
        params=model_from(values),
        load=LoadProfile(values['mL'], values['load_case'], values['mL_mod_freq_hz']),
        noise=SensorNoiseConfig(
            enabled=values['noise'],
            seed=values['seed'],
            position_range=values['position_range'],
            pressure_range=values['pressure_range'],
            position_frac=values['position_noise_frac'],
            pressure_frac=values['pressure_noise_frac'],
            velocity_std=values['velocity_noise_std'],
        ),
        rate_hz=values['rate_hz'],
        max_step=values['max_step'],
        i_max=values['i_max'],
        stroke=values['stroke'],
    )
