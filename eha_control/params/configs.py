"""Validated parameter values into the core's configuration objects (controller, reference)."""

from __future__ import annotations

from typing import Any

from eha_control.core.controller import CascadeGains, ControllerConfig
from eha_control.core.model import EHAParams
from eha_control.core.observer import ObserverGains
from eha_control.core.reference import Reference, make_reference

__all__ = ['controller_config', 'model_from', 'reference_from']


def model_from(values: dict[str, Any]) -> EHAParams:
    return EHAParams(**{n: float(values[n]) for n in EHAParams.__dataclass_fields__})



def controller_config(values: dict[str, Any]) -> ControllerConfig:
    """``ControllerConfig`` from validated ``eha_controller`` parameters."""
    return ControllerConfig(
        model=model_from(values),
        gains=CascadeGains(values['K1'], values['K2'], values['K3']),
        design=values['design'],
        pole_real=values['pole_real'],
        pole_wn=values['pole_wn'],
        pole_zeta=values['pole_zeta'],
        keep_mode=values['keep_mode'],
        observer=values['observer'],
        observer_gains=ObserverGains(values['Ka'], values['mu']),
        mL_init=values['mL_init'],
        sign_mode=values['sign_mode'],
        rate_hz=values['rate_hz'],
        delay_comp=values['delay_comp'],
        lead_s=values['lead_s'],
        i_max=values['i_max'],
        flow_adapt=values['flow_adapt'],
        flow_adapt_rate=values['flow_adapt_rate'],
        flow_adapt_filter=values['flow_adapt_filter'],
        flow_adapt_leak=values['flow_adapt_leak'],
        flow_adapt_regression=values['flow_adapt_regression'],
        observer_hold_correction=values['observer_hold_correction'],
        feedback_filter=values['feedback_filter'],
    )


def reference_from(values: dict[str, Any]) -> Reference:
    """The reference profile of validated ``eha_reference`` parameters."""
    return make_reference(values)


