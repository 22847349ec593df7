"""Offline closed loop: plant + sensor noise + sampled controller + transport delay, no ROS.

``simulate`` runs the controller at the sample rate with zero-order hold and ``delay`` whole
samples of transport delay (the command computed from sample k acts from sample k + delay),
the plant integrated finely in between.  It is the reference the ROS lockstep run must match.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from eha_control.core.baselines import make_controller
from eha_control.core.metrics import Metrics, compute_metrics
from eha_control.params import controller_config, reference_from
from eha_sim.config import plant_config
from eha_msgs_py.units import force_from_pressure, pressure_from_force
from eha_sim.plant import Plant

__all__ = ['SimResult', 'simulate']


@dataclass
class SimResult:
    """Per-sample arrays (index k = time k / rate) and the run's metrics."""

    t: np.ndarray  #: sample times [s]
    x: np.ndarray  #: true state at the sample (n, 3) [m, m/s, Pa]
    y: np.ndarray  #: measured state the controller got (n, 3)
    ref: np.ndarray  #: x1d and derivatives at the sample time (n, 4)
    u: np.ndarray  #: command computed at the sample [A]
    u_applied: np.ndarray  #: current the plant applied over [t_k, t_k+1) [A]
    mL: np.ndarray  #: true load amplitude [N]
    mL_hat: np.ndarray  #: observer estimate [N]
    tau: np.ndarray  #: true load force [N]
    tau_hat: np.ndarray  #: estimated load force at the measured position [N]
    metrics: Metrics
    params: dict[str, dict[str, Any]]


def simulate(
    params: dict[str, dict[str, Any]],
    duration: float = 2.0,
    delay: int = 0,
) -> SimResult:
    """Run the closed loop for ``duration`` seconds with validated ``params``."""
    if delay < 0:
        msg = f'delay must be >= 0 samples, got {delay}'
        raise ValueError(msg)
    pc = plant_config(params['eha_sim'])
    cc = controller_config(params['eha_controller'])
    if abs(pc.rate_hz - cc.rate_hz) > 1e-9 * pc.rate_hz:
        msg = f'eha_sim.rate_hz ({pc.rate_hz}) and eha_controller.rate_hz ({cc.rate_hz}) differ'
        raise ValueError(msg)
    reference = reference_from(params['eha_reference'])
    plant = Plant(pc)
    ctrl = make_controller(params['eha_controller'])
    n = int(round(duration * pc.rate_hz)) + 1
    dt = plant.dt
    a_plant, a_model = pc.params.A, cc.model.A
    t = np.arange(n) * dt
    x = np.empty((n, 3))
    y = np.empty((n, 3))
    ref = np.empty((n, 4))
    u = np.empty(n)
    u_applied = np.empty(n)
    mL = np.empty(n)
    mL_hat = np.empty(n)
    tau = np.empty(n)
    tau_hat = np.empty(n)
    in_flight: deque[float] = deque([0.0] * delay)
    load, d_model = pc.load, cc.model.d
    lim = pc.i_max
    diverged_at = None
    for k in range(n):
        tk = k * dt
        xk = plant.x
        y1, y2, y3 = plant.measure()
        y3 = pressure_from_force(a_model, force_from_pressure(a_plant, y3))
        uk = ctrl.step(tk, y1, y2, y3, reference.sample(ctrl.ref_time(tk)))
        in_flight.append(uk)
        ua = in_flight.popleft()
        x[k] = xk
        y[k] = (y1, y2, y3)
        ref[k] = reference.sample(tk)
        u[k] = uk
        u_applied[k] = max(-lim, min(lim, ua))
        mL[k] = load.amplitude(tk)
        mL_hat[k] = ctrl.mL_hat
        tau[k] = plant.tau_l(tk, xk[0])
        tau_hat[k] = ctrl.mL_hat * math.sin(d_model * y1)
        if not (math.isfinite(xk[0]) and abs(xk[0]) < 1.0 and abs(xk[2]) < 10 * pc.params.Ps):
            diverged_at = k
            break
        if k < n - 1:
            plant.advance(ua)
    if diverged_at is not None:
        m = diverged_at + 1
        t, x, y, ref, u, u_applied = t[:m], x[:m], y[:m], ref[:m], u[:m], u_applied[:m]
        mL, mL_hat, tau, tau_hat = mL[:m], mL_hat[:m], tau[:m], tau_hat[:m]
    metrics = compute_metrics(
        t=t,
        x1=x[:, 0],
        x1d=ref[:, 0],
        u=u,
        mL=mL,
        mL_hat=mL_hat,
        i_max=min(cc.i_max, pc.i_max),
        position_limit=pc.noise.position_range / 2.0,
        diverged=diverged_at is not None,
        duration=duration,
    )
    return SimResult(t, x, y, ref, u, u_applied, mL, mL_hat, tau, tau_hat, metrics, params)
