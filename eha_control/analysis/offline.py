"""Offline closed loop: plant + sensor noise + sampled controller at the live loop's timing.

``simulate`` runs ``loop.run_loop`` for one parameter set: the controller at the sample rate
with zero-order hold, ``delay`` samples of command deadline, the samples sent
``samples_per_message`` at a time and answered with ``horizon`` currents (with 1 and 1, the
command computed from sample k acts from sample k + delay), the plant integrated finely in
between.  It is the reference the ROS lockstep run must match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from eha_control.analysis.loop import LoopTiming, ScalarPlant, run_loop
from eha_control.core.baselines import make_controller
from eha_control.core.metrics import Metrics, compute_metrics
from eha_control.params import controller_config, reference_from
from eha_sim.config import plant_config
from eha_sim.plant import Plant

__all__ = ['SimResult', 'simulate']


@dataclass
class SimResult:
    """Per-sample arrays (index k = time k / rate) and the run's metrics."""

    t: np.ndarray  #: sample times [s]
    x: np.ndarray  #: true state at the sample (n, 3) [m, m/s, Pa]
    y: np.ndarray  #: measured state the controller got (n, 3)
    ref: np.ndarray  #: x1d and derivatives at the sample time (n, 4)
    u: np.ndarray  #: the current the plant applied over [t_k, t_k+1) [A]
    u_applied: np.ndarray  #: the same (kept for the callers that name it so)
    mL: np.ndarray  #: true load amplitude [N]
    mL_hat: np.ndarray  #: observer estimate [N]
    tau: np.ndarray  #: true load force [N]
    tau_hat: np.ndarray  #: estimated load force at the measured position [N]
    metrics: Metrics
    params: dict[str, dict[str, Any]]
    source: np.ndarray  #: where the current of each sample came from (eha_sim.horizon codes)
    timing: LoopTiming


def simulate(
    params: dict[str, dict[str, Any]],
    duration: float = 2.0,
    delay: int = 0,
) -> SimResult:
    """Run the closed loop for ``duration`` seconds with validated ``params``: ``delay``
    samples of command deadline, ``eha_sim.samples_per_message`` samples per message and
    ``eha_controller.horizon`` currents per command (``loop.LoopTiming``)."""
    if delay < 0:
        msg = f'delay must be >= 0 samples, got {delay}'
        raise ValueError(msg)
    timing = LoopTiming.from_params(params, delay)
    pc = plant_config(params['eha_sim'])
    cc = controller_config(params['eha_controller'])
    if abs(pc.rate_hz - cc.rate_hz) > 1e-9 * pc.rate_hz:
        msg = f'eha_sim.rate_hz ({pc.rate_hz}) and eha_controller.rate_hz ({cc.rate_hz}) differ'
        raise ValueError(msg)
    reference = reference_from(params['eha_reference'])
    plant = Plant(pc)
    side = ScalarPlant(plant)
    ctrl = make_controller(params['eha_controller'])
    n = int(round(duration * pc.rate_hz)) + 1
    dt = plant.dt
    t = np.arange(n) * dt
    x, y, ref = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 4))
    u, source = np.empty(n), np.empty(n, dtype=np.int8)
    mL, mL_hat, tau, tau_hat = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    load, d_model = pc.load, cc.model.d

    def record(k: int, yk: tuple[float, float, float], uk: float, src: int) -> None:
        tk = k * dt
        x[k] = xk = plant.x
        y[k] = yk
        ref[k] = reference.sample(tk)
        u[k], source[k] = uk, src
        mL[k] = load.amplitude(tk)
        mL_hat[k] = ctrl.mL_hat
        tau[k] = plant.tau_l(tk, xk[0])
        tau_hat[k] = ctrl.mL_hat * math.sin(d_model * yk[0])

    m = run_loop(side, ctrl, reference, timing, n, (pc.params.A, cc.model.A), record)
    if m < n:
        t, x, y, ref, u, source = t[:m], x[:m], y[:m], ref[:m], u[:m], source[:m]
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
        diverged=side.diverged_at is not None,
        duration=duration,
    )
    metrics['stroke_contacts'] = plant.stroke_contacts
    metrics['stroke_samples'] = plant.stroke_samples
    return SimResult(t, x, y, ref, u, u, mL, mL_hat, tau, tau_hat, metrics, params, source,
                     timing)
