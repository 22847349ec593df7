"""``eha robust``: vectorised Monte-Carlo over plant parameters — pure NumPy, no ROS.

N closed loops run at once, every quantity an array of shape (N,).  Run i's *plant* has
alpha, beta, gamma, m, Ps and mL drawn uniformly within +-spread of the file's values
(``eha_sim``); the *controller* keeps its nominal model (``eha_controller``), as a real
controller would.  Run i's sensor noise is seeded with ``eha_sim.seed + i``.

The loop is ``offline.simulate`` written over arrays, operation for operation:

* the plant is ``model.ETDIntegrator`` (ETDRK2 with the exact linear part) with per-run
  matrices (its two matrix-vector products one ``einsum`` over the runs), the same sub-step
  h = T / ceil(T / max_step), zero-order hold, the same load tau_L = mL(t) sin(d x1) and the
  same noise draws (``SensorNoise``: three normals per sample);
* the controller is ``controller.Controller``: the load observer (``LoadObserver.update``
  itself runs on the arrays; only its ``z_dot`` is re-written with NumPy), the model-based
  prediction over the ``delay_comp`` commands in flight (the nominal ``ETDIntegrator``), the
  reference lead, the ``cascade``/``poles``/``discrete`` laws (``cascade_law``,
  ``sigma_law``, ``discrete_law``), both ``sign_mode`` rules and the current limit;
* the metrics are ``metrics.compute_metrics`` column by column.

``test/test_robust.py`` proves it: each column of a batch equals ``offline.simulate`` of that
parameter set and seed (x1 within 1e-9 m).  A diverged run is frozen where it left the
envelope (|x1| >= 1 m, non-finite, |x3| >= 10 Ps) and counted unstable.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from eha_control.core.controller import ControllerConfig
from eha_control.core.metrics import TRANSIENT_S
from eha_control.core.model import EHAParams, ETDIntegrator
from eha_control.core.observer import LoadObserver
from eha_control.params import controller_config, reference_from
from eha_sim.config import plant_config

__all__ = ['DRAWN', 'BatchResult', 'draw_factors', 'simulate_batch', 'summary']

#: plant parameters drawn per run (``eha_sim`` names); mL is the load amplitude
DRAWN = ('alpha', 'beta', 'gamma', 'm', 'Ps', 'mL')


@dataclass
class BatchResult:
    """Per-run figures (arrays of shape (N,)) of one batch."""

    factors: dict[str, np.ndarray]  #: plant value / nominal, per drawn parameter
    seeds: np.ndarray  #: noise seed per run
    rms_e1_m: np.ndarray  #: nan where the run was unstable
    max_abs_e1_m: np.ndarray
    peak_abs_u_A: np.ndarray
    rms_u_A: np.ndarray
    stable: np.ndarray  #: bool
    t: np.ndarray  #: sample times (n,)
    x: np.ndarray | None = None  #: true state (n, N, 3) with ``record=True``
    u: np.ndarray | None = None  #: commanded current (n, N) with ``record=True``
    wall_s: float = 0.0  #: wall-clock time of the batch [s]
    cpu_s: float = 0.0  #: CPU time of this process during the batch [s]


def draw_factors(n: int, spread: float, seed: int) -> dict[str, np.ndarray]:
    """Uniform factors in [1 - spread, 1 + spread] for each of ``DRAWN``, shape (n,)."""
    if not 0.0 <= spread < 1.0:
        msg = f'spread must be in [0, 1), got {spread!r}'
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, size=(len(DRAWN), n))
    return {name: 1.0 + spread * u[i] for i, name in enumerate(DRAWN)}


# --------------------------------------------------------------------------- vector pieces
class _VecObserver(LoadObserver):
    """``LoadObserver`` on arrays: its own ``update``/``estimate``; ``z_dot`` with np.sin."""

    def z_dot(self, x1: Any, x2: Any, x3: Any, mL_hat: Any) -> Any:
        p, ka, mu = self.model, self.gains.Ka, self.gains.mu
        force = -p.k * x1 - p.b * x2 + p.A * x3 - mL_hat * np.sin(p.d * x1)
        return ka * x2 ** (mu + 1) + mu * ka * x2 ** (mu - 1) * x1 / p.m * force


class _VecETD:
    """``ETDIntegrator.step`` over N states, with one matrix set per run or a shared one."""

    def __init__(self, integrators: list[ETDIntegrator]) -> None:
        def col(get: Any) -> np.ndarray:
            return np.array([get(it) for it in integrators], dtype=float)

        self.h = integrators[0].h
        self.e = [[col(lambda it, i=i, j=j: it._e[i][j]) for j in range(3)] for i in range(3)]
        self.p1 = [[col(lambda it, i=i, j=j: it._p1[i][j]) for j in range(2)] for i in range(3)]
        self.p2 = [[col(lambda it, i=i, j=j: it._p2[i][j]) for j in range(2)] for i in range(3)]
        self.inv_m = col(lambda it: it._inv_m)
        self.g = col(lambda it: it._g)
        self.ps = col(lambda it: it._ps)
        if len(integrators) == 1:  # shared (the controller's model): plain floats
            self.e = [[float(v[0]) for v in row] for row in self.e]
            self.p1 = [[float(v[0]) for v in row] for row in self.p1]
            self.p2 = [[float(v[0]) for v in row] for row in self.p2]
            self.inv_m, self.g, self.ps = float(self.inv_m[0]), float(self.g[0]), float(self.ps[0])

    def _n3(self, x3: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        arg = self.ps - s * x3
        return np.where(arg > 0.0, self.g * np.sqrt(np.maximum(arg, 0.0)) * u, 0.0)

    def step(self, x1: np.ndarray, x2: np.ndarray, x3: np.ndarray, u: np.ndarray,
             s: np.ndarray, tau0: Any, tau1: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One step h; ``tau0(x1)``/``tau1(a1)`` give the load force at t and t + h."""
        e, p1, p2 = self.e, self.p1, self.p2
        n2 = -tau0(x1) * self.inv_m
        n3 = self._n3(x3, u, s)
        a1 = e[0][0] * x1 + e[0][1] * x2 + e[0][2] * x3 + p1[0][0] * n2 + p1[0][1] * n3
        a2 = e[1][0] * x1 + e[1][1] * x2 + e[1][2] * x3 + p1[1][0] * n2 + p1[1][1] * n3
        a3 = e[2][0] * x1 + e[2][1] * x2 + e[2][2] * x3 + p1[2][0] * n2 + p1[2][1] * n3
        d2 = -tau1(a1) * self.inv_m - n2
        d3 = self._n3(a3, u, s) - n3
        return (
            a1 + p2[0][0] * d2 + p2[0][1] * d3,
            a2 + p2[1][0] * d2 + p2[1][1] * d3,
            a3 + p2[2][0] * d2 + p2[2][1] * d3,
        )


class _BatchPlant:
    """N plants, each with its own ``ETDIntegrator`` matrices, advanced one sample at a time.

    The same ETDRK2 step as ``ETDIntegrator.step`` (and as ``_VecETD``), arranged for speed:
    the state is one (3, N) array and the two matrix-vector products of a step are single
    ``einsum`` calls over the runs; the load term folds -mL(t)/m into one factor.  Only the
    order of the floating-point sums differs from the scalar step (~1e-16 relative).
    """

    def __init__(self, integrators: list[ETDIntegrator], mL: np.ndarray, d: float,
                 case: int, mod_freq_hz: float) -> None:
        n = len(integrators)
        self.h = integrators[0].h
        m1 = np.empty((3, 5, n))  # [e^{Lh} | h phi1 columns 1, 2] per run
        m2 = np.empty((3, 2, n))  # h phi2 columns 1, 2 per run
        for k, it in enumerate(integrators):
            for i in range(3):
                m1[i, 0:3, k] = it._e[i]
                m1[i, 3:5, k] = it._p1[i]
                m2[i, :, k] = it._p2[i]
        self.m1, self.m2 = m1, m2
        self.g = np.array([it._g for it in integrators])
        self.ps = np.array([it._ps for it in integrators])
        self.neg_load = -mL * np.array([it._inv_m for it in integrators])  # -mL / m
        self.d, self.case, self.f = d, case, mod_freq_hz
        self.z = np.empty((5, n))  # [x1, x2, x3, n2, n3] at the start of a step
        self.dn = np.empty((2, n))
        self.a = np.empty((3, n))
        self.corr = np.empty((3, n))

    def _mod(self, t: float) -> float:
        return 1.0 + math.sin(2.0 * math.pi * self.f * t) if self.case == 2 else 1.0

    def advance(self, x: np.ndarray, u: np.ndarray, t0: float, substeps: int) -> np.ndarray:
        """``substeps`` steps of h from t0 with the current u held; x is (3, N)."""
        s = np.where(u < 0.0, -1.0, 1.0)
        gu = self.g * u
        z, dn, h, d = self.z, self.dn, self.h, self.d
        a, corr = self.a, self.corr
        z[0:3] = x
        for i in range(substeps):
            t = t0 + i * h
            load0 = self.neg_load if self.case != 2 else self.neg_load * self._mod(t)
            load1 = self.neg_load if self.case != 2 else self.neg_load * self._mod(t + h)
            np.multiply(load0, np.sin(d * z[0]), out=z[3])
            np.multiply(gu, np.sqrt(np.maximum(self.ps - s * z[2], 0.0)), out=z[4])
            np.einsum('ijn,jn->in', self.m1, z, out=a)
            np.subtract(load1 * np.sin(d * a[0]), z[3], out=dn[0])
            np.subtract(gu * np.sqrt(np.maximum(self.ps - s * a[2], 0.0)), z[4], out=dn[1])
            np.einsum('ijn,jn->in', self.m2, dn, out=corr)
            np.add(a, corr, out=z[0:3])
        return z[0:3].copy()


def _root(p: EHAParams, x3: np.ndarray, sign_u: np.ndarray) -> np.ndarray:
    arg = p.Ps - sign_u * x3
    return np.where(arg > 0.0, np.sqrt(np.maximum(arg, 0.0)), 0.0)


def _divide(p: EHAParams, bracket: np.ndarray, root: np.ndarray) -> np.ndarray:
    ok = root > 0.0
    return np.where(ok, bracket / (p.valve_gain * np.where(ok, root, 1.0)), 0.0)


class _VecFlow:
    """``flow_adapt.FlowGainEstimator.update``/``hold`` over N runs (arrays of shape (N,)).

    Written operation for operation from the scalar estimator (which has branches, so it
    cannot run on arrays itself); its derived constants (forgetting, leakage, filter pole,
    regressor scale) are taken from a scalar instance.  ``test_robust.py`` compares the batch
    with ``offline.simulate`` with ``flow_adapt`` on, so a change to one and not the other fails.
    """

    def __init__(self, cfg: ControllerConfig, n: int) -> None:
        from eha_control.core import flow_adapt as fa

        est = fa.FlowGainEstimator(cfg.model, cfg.dt, cfg.flow_adapt_rate, cfg.flow_adapt_filter,
                                   cfg.flow_adapt_leak, cfg.i_max)
        self.fa, self.p, self.dt = fa, cfg.model, cfg.dt
        self.lam, self.sigma, self.decay, self.scale = est.lam, est.sigma, est.decay, est.scale
        z = np.zeros(n)
        self.theta = np.ones(n)
        self.c, self.Y, self.Phi = z.copy(), z.copy(), z.copy()
        self.P11, self.P12, self.P22 = np.full(n, fa.P_MAX), z.copy(), np.full(n, fa.P_MAX)
        self.x2p, self.x3p, self.u_hold = z.copy(), z.copy(), z.copy()
        self._primed = False

    def update(self, y2: np.ndarray, y3: np.ndarray) -> np.ndarray:
        fa = self.fa
        if self._primed:
            p, dt = self.p, self.dt
            x3a = 0.5 * (self.x3p + y3)
            lhs = (y3 - self.x3p) + dt * (p.beta * x3a + p.alpha * 0.5 * (self.x2p + y2))
            u = self.u_hold
            arg = p.Ps - np.where(u >= 0.0, x3a, -x3a)
            q = np.where(arg > 0.0, dt * p.valve_gain * np.sqrt(np.maximum(arg, 0.0)) * u, 0.0)
            self.Y = self.decay * self.Y + lhs
            phi_prev = self.Phi
            self.Phi = self.decay * self.Phi + q
            f1 = self.Phi / self.scale
            f2 = (self.Phi - phi_prev) / self.scale * fa.G_SCALE
            y = self.Y / self.scale
            ex = f1 * f1 + f2 * f2
            wd = np.sqrt(ex / (ex + fa.EXC_SQ))  # excitation weighting of the regression
            f1, f2, y = f1 * wd, f2 * wd, y * wd
            p11, p12, p22 = self.P11, self.P12, self.P22
            a1, a2 = p11 * f1 + p12 * f2, p12 * f1 + p22 * f2
            den = 1.0 + f1 * a1 + f2 * a2
            k1, k2 = a1 / den, a2 / den
            e = y - self.theta * f1 - self.c * f2
            w_rest = fa.PHI0_SQ / (ex + fa.PHI0_SQ)
            th = self.theta + k1 * e - self.sigma * (self.theta - 1.0) * w_rest
            cc = self.c + k2 * e - self.sigma * self.c * w_rest
            g = (1.0 + self.lam * (1.0 - w_rest)) * (1.0 - self.sigma * w_rest)
            self.P11 = np.minimum(fa.P_MAX, (p11 - k1 * a1) * g)
            self.P12 = (p12 - k1 * a2) * g
            self.P22 = np.minimum(fa.P_MAX, (p22 - k2 * a2) * g)
            lim = 0.99 * np.sqrt(self.P11 * self.P22)
            self.P12 = np.clip(self.P12, -lim, lim)
            self.theta = np.clip(th, fa.THETA_MIN, fa.THETA_MAX)
            self.c = np.clip(cc, -fa.C_MAX, fa.C_MAX)
        self.x2p, self.x3p = y2, y3
        self._primed = True
        return self.theta

    def hold(self, u: np.ndarray) -> None:
        self.u_hold = u


class _VecController:
    """``controller.Controller.step`` over N runs sharing one configuration."""

    def __init__(self, cfg: ControllerConfig, n: int) -> None:
        if cfg.design not in ('cascade', 'poles', 'discrete'):
            msg = f'eha robust: design {cfg.design!r} is not vectorised'
            raise ValueError(msg)
        self.cfg = cfg
        self.dt = cfg.dt
        self.n = n
        self.observer = _VecObserver(cfg.model, cfg.observer_gains, cfg.mL_init)
        self._sigma = cfg.sigma
        self.K: tuple[float, float, float] | None = None
        if cfg.design == 'discrete':
            from eha_control.core.controller import discrete_poles, place_discrete, zoh_model

            phi, gam = zoh_model(cfg.model, self.dt)
            self.K = tuple(float(v) for v in place_discrete(phi, gam, discrete_poles(cfg)))
        self._predictor = (_VecETD([ETDIntegrator(cfg.model, self.dt)])
                           if cfg.delay_comp > 0 else None)
        self.u_prev = np.zeros(n)
        self.mL_hat = np.full(n, float(cfg.mL_init))
        self.pending: deque[np.ndarray] = deque(np.zeros(n) for _ in range(cfg.delay_comp))
        #: flow_adapt: flow_adapt.FlowGainEstimator over the runs
        self.flow = _VecFlow(cfg, n) if getattr(cfg, 'flow_adapt', False) else None
        self.theta_hat = np.ones(n)

    def ref_time(self, t: float) -> float:
        return t + self.cfg.delay_comp * self.dt + self.cfg.lead_s

    def predict(self, t: float, x1: np.ndarray, x2: np.ndarray,
                x3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._predictor is None:
            return (x1, x2, x3)
        mL_hat, d = self.mL_hat, self.cfg.model.d

        def tau(q1: np.ndarray) -> np.ndarray:
            return mL_hat * np.sin(d * q1)

        for u in self.pending:
            s = np.where(u < 0.0, -1.0, 1.0)
            if self.flow is not None:
                u = self.theta_hat * u
            x1, x2, x3 = self._predictor.step(x1, x2, x3, u, s, tau, tau)
        return (x1, x2, x3)

    def step(self, t: float, y1: np.ndarray, y2: np.ndarray, y3: np.ndarray,
             ref: tuple[float, float, float, float]) -> np.ndarray:
        cfg = self.cfg
        if cfg.observer:
            self.mL_hat = self.observer.update(y1, y2, y3, self.dt)
        if self.flow is not None:
            self.theta_hat = self.flow.update(y2, y3)
        x1, x2, x3 = self.predict(t, y1, y2, y3)
        if cfg.sign_mode == 'numerator':
            plus = np.ones(self.n)
            u, bracket = self._law(x1, x2, x3, ref, plus)
            neg = bracket < 0.0
            if np.any(neg):
                u_neg, _ = self._law(x1, x2, x3, ref, -plus)
                u = np.where(neg, u_neg, u)
        else:
            u, _ = self._law(x1, x2, x3, ref, np.where(self.u_prev < 0.0, -1.0, 1.0))
        if self.flow is not None:
            u = u / self.theta_hat
        u = np.where(np.isfinite(u), u, 0.0)
        u = np.clip(u, -cfg.i_max, cfg.i_max)
        self.u_prev = u
        if self._predictor is not None:
            if self.flow is not None:
                self.flow.hold(self.pending[0])
            self.pending.append(u)
            self.pending.popleft()
        elif self.flow is not None:
            self.flow.hold(u)
        return u

    def _law(self, x1: np.ndarray, x2: np.ndarray, x3: np.ndarray,
             ref: tuple[float, float, float, float],
             sign_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, cfg = self.cfg.model, self.cfg
        r0, r1, r2, r3 = ref
        m, a_, k, b = p.m, p.A, p.k, p.b
        mL_hat = self.mL_hat
        if self.K is not None:  # controller.discrete_law
            gain = self.K
            sd, cd = math.sin(p.d * r0), math.cos(p.d * r0)
            tau_d = mL_hat * sd
            tau_d1 = mL_hat * cd * p.d * r1
            x3d = (m * r2 + b * r1 + k * r0 + tau_d) / a_
            x3d_dot = (m * r3 + b * r2 + k * r1 + tau_d1) / a_
            q_d = x3d_dot + p.alpha * r1 + p.beta * x3d
            q_d_dot = p.alpha * r2 + p.beta * x3d_dot
            e1, e2, e3 = x1 - r0, x2 - r1, x3 - x3d
            bracket = q_d + 0.5 * self.dt * q_d_dot - (gain[0] * e1 + gain[1] * e2 + gain[2] * e3)
        elif cfg.design == 'poles':  # controller.sigma_law
            s1, s2, s3 = self._sigma
            s_dx1, c_dx1 = np.sin(p.d * x1), np.cos(p.d * x1)
            tau = mL_hat * s_dx1
            x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
            e1, e2, e3 = x1 - r0, x2 - r1, x2_dot - r2
            jerk = r3 - s1 * e3 - s2 * e2 - s3 * e1
            tau_dot = mL_hat * c_dx1 * p.d * x2
            x3_dot = (m * jerk + k * x2 + b * x2_dot + tau_dot) / a_
            bracket = x3_dot + p.alpha * x2 + p.beta * x3
        else:  # controller.cascade_law
            g = cfg.gains
            k1, k2, k3 = g.K1, g.K2, g.K3
            s_dx1, c_dx1 = np.sin(p.d * x1), np.cos(p.d * x1)
            tau = mL_hat * s_dx1
            x3d = (m * r2 + b * r1 + k * r0) / a_
            x3d_dot = (m * r3 + b * r2 + k * r1) / a_
            e1 = x1 - r0
            e2 = x2 - (r1 - k1 * e1)
            c1 = k - b * k1 + m * k1 * k1
            c2 = b - m * k1 - m * k2
            x3s = x3d + (c1 * e1 + c2 * e2 + tau) / a_
            e3 = x3 - x3s
            x2_dot = (-k * x1 - b * x2 + a_ * x3 - tau) / m
            e1_dot = x2 - r1
            e2_dot = x2_dot - r2 + k1 * e1_dot
            tau_dot = mL_hat * c_dx1 * p.d * x2
            x3s_dot = x3d_dot + (c1 * e1_dot + c2 * e2_dot + tau_dot) / a_
            bracket = p.alpha * x2 + p.beta * x3 - k3 * e3 + x3s_dot
        return _divide(p, bracket, _root(p, x3, sign_u)), bracket


# --------------------------------------------------------------------------- the batch
def simulate_batch(
    params: dict[str, dict[str, Any]],
    factors: dict[str, np.ndarray],
    duration: float = 2.0,
    delay: int = 0,
    *,
    seeds: np.ndarray | None = None,
    record: bool = False,
) -> BatchResult:
    """Run N = len(factors[...]) closed loops at once; plant parameter = nominal * factor."""
    t_start, c_start = time.perf_counter(), time.process_time()
    if delay < 0:
        msg = f'delay must be >= 0 samples, got {delay}'
        raise ValueError(msg)
    sim, ctl = params['eha_sim'], params['eha_controller']
    if ctl.get('controller', 'flatness_observer') not in ('flatness_observer', 'flatness'):
        msg = (f"eha robust runs the flatness controller; eha_controller.controller = "
               f"{ctl['controller']!r} is not vectorised")
        raise ValueError(msg)
    n_runs = len(next(iter(factors.values())))
    unknown = set(factors) - set(DRAWN)
    if unknown:
        msg = f'cannot draw {sorted(unknown)}; drawn parameters are {", ".join(DRAWN)}'
        raise ValueError(msg)
    cc = controller_config(ctl)
    if ctl.get('controller') == 'flatness':
        from dataclasses import replace

        cc = replace(cc, observer=False)
    pcs = []
    for i in range(n_runs):
        values = dict(sim)
        for name, f in factors.items():
            values[name] = sim[name] * float(f[i])
        pcs.append(plant_config(values))
    pc0 = pcs[0]
    if abs(pc0.rate_hz - cc.rate_hz) > 1e-9 * pc0.rate_hz:
        msg = f'eha_sim.rate_hz ({pc0.rate_hz}) and eha_controller.rate_hz ({cc.rate_hz}) differ'
        raise ValueError(msg)
    if seeds is None:
        seeds = int(sim['seed']) + np.arange(n_runs)
    seeds = np.asarray(seeds, dtype=np.int64)
    reference = reference_from(params['eha_reference'])
    dt = 1.0 / pc0.rate_hz
    substeps = max(1, math.ceil(dt / pc0.max_step - 1e-9))
    h = dt / substeps
    ctrl = _VecController(cc, n_runs)
    n = int(round(duration * pc0.rate_hz)) + 1
    t = np.arange(n) * dt

    # sensor noise: run i draws exactly what SensorNoise(seed_i) would, 3 normals per sample
    noise_cfg = pc0.noise
    sig = noise_cfg.sigma
    if noise_cfg.enabled:
        noise = np.empty((3, n, n_runs))
        for i, s in enumerate(seeds):
            noise[:, :, i] = np.random.default_rng(int(s)).standard_normal((n, 3)).T
    mL = np.array([pc.load.mL for pc in pcs])
    plant = _BatchPlant([ETDIntegrator(pc.params, h) for pc in pcs], mL, pc0.params.d,
                        pc0.load.case, pc0.load.mod_freq_hz)
    a_plant, a_model = pc0.params.A, cc.model.A
    lim_plant = pc0.i_max
    ps_plant = np.array([pc.params.Ps for pc in pcs])
    pos_limit = noise_cfg.position_range / 2.0

    x = np.repeat(np.asarray(pc0.x0, dtype=float)[:, None], n_runs, axis=1)  # (3, N)
    alive = np.ones(n_runs, dtype=bool)
    x1_hist = np.full((n, n_runs), np.nan)
    u_hist = np.full((n, n_runs), np.nan)
    x_hist = np.full((n, n_runs, 3), np.nan) if record else None
    ref_hist = np.empty(n)
    in_flight: deque[np.ndarray] = deque(np.zeros(n_runs) for _ in range(delay))

    with np.errstate(all='ignore'):
        for k in range(n):
            tk = k * dt
            x1, x2, x3 = x[0], x[1], x[2]
            if noise_cfg.enabled:
                y1 = x1 + sig[0] * noise[0, k]
                y2 = x2 + sig[1] * noise[1, k]
                y3 = x3 + sig[2] * noise[2, k]
            else:
                y1, y2, y3 = x1, x2, x3
            y3 = (a_plant * y3) / a_model
            uk = ctrl.step(tk, y1, y2, y3, reference.sample(ctrl.ref_time(tk)))
            in_flight.append(uk)
            ua = in_flight.popleft()
            ref_hist[k] = reference.sample(tk)[0]
            x1_hist[k] = np.where(alive, x1, np.nan)
            u_hist[k] = np.where(alive, uk, np.nan)
            if x_hist is not None:
                x_hist[k, :, 0], x_hist[k, :, 1], x_hist[k, :, 2] = x1, x2, x3
            alive &= np.isfinite(x1) & (np.abs(x1) < 1.0) & (np.abs(x3) < 10.0 * ps_plant)
            if k == n - 1:
                break
            u = np.clip(np.where(alive, ua, 0.0), -lim_plant, lim_plant)
            x = np.where(alive, plant.advance(x, u, tk, substeps), x)

    # metrics.compute_metrics, column by column
    e1 = x1_hist - ref_hist[:, None]
    after = t >= TRANSIENT_S
    finite = np.all(np.isfinite(e1), axis=0) & np.all(np.isfinite(u_hist), axis=0)
    e_after = e1[after]
    rms = np.sqrt(np.mean(e_after**2, axis=0))
    mx = np.max(np.abs(e_after), axis=0)
    i_lim = min(cc.i_max, pc0.i_max)
    at_limit = np.abs(u_hist) >= i_lim * (1.0 - 1e-9)
    late = t >= 0.5 * duration
    saturated_late = np.any(at_limit & late[:, None], axis=0)
    left_range = np.any(np.abs(x1_hist) > pos_limit, axis=0)
    stable = finite & alive & ~saturated_late & ~left_range & (t[-1] >= duration - 1.5 * dt)
    peak_u = np.max(np.abs(u_hist), axis=0)
    rms_u = np.sqrt(np.mean(u_hist**2, axis=0))
    bad = ~finite
    for arr in (rms, mx, peak_u, rms_u):
        arr[bad] = np.nan
    return BatchResult(
        factors={k_: np.asarray(v, dtype=float) for k_, v in factors.items()},
        seeds=seeds, rms_e1_m=rms, max_abs_e1_m=mx, peak_abs_u_A=peak_u, rms_u_A=rms_u,
        stable=stable, t=t, x=x_hist, u=u_hist if record else None,
        wall_s=time.perf_counter() - t_start, cpu_s=time.process_time() - c_start)


def summary(res: BatchResult) -> dict[str, Any]:
    """Distribution of RMS e1 over the stable runs, fraction stable, worst parameter set."""
    n = len(res.stable)
    ok = res.stable & np.isfinite(res.rms_e1_m)
    out: dict[str, Any] = {'runs': n, 'stable_fraction': float(np.count_nonzero(ok)) / n}
    if np.any(ok):
        r = res.rms_e1_m[ok]
        worst = int(np.flatnonzero(ok)[int(np.argmax(r))])
        out.update({
            'rms_e1_m': {'median': float(np.median(r)), 'p95': float(np.percentile(r, 95)),
                         'worst': float(np.max(r)), 'best': float(np.min(r))},
            'max_abs_e1_m': {'median': float(np.median(res.max_abs_e1_m[ok])),
                             'p95': float(np.percentile(res.max_abs_e1_m[ok], 95)),
                             'worst': float(np.max(res.max_abs_e1_m[ok]))},
            'peak_abs_u_A': {'median': float(np.median(res.peak_abs_u_A[ok])),
                             'worst': float(np.max(res.peak_abs_u_A[ok]))},
            'worst_run': {'index': worst, 'seed': int(res.seeds[worst]),
                          'factors': {k: float(v[worst]) for k, v in res.factors.items()}},
        })
    unstable = np.flatnonzero(~ok)
    out['unstable_runs'] = [
        {'index': int(i), 'seed': int(res.seeds[i]),
         'factors': {k: float(v[i]) for k, v in res.factors.items()}} for i in unstable[:10]]
    return out
