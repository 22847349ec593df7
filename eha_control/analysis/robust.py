"""``eha robust``: N closed loops at once on NumPy arrays — pure NumPy, no ROS.

Run i's *plant* has alpha, beta, gamma, m, Ps and mL drawn uniformly within +-spread of the
file's values (``eha_sim``); the *controller* keeps its nominal model (``eha_controller``), as
a real controller would.  Run i's sensor noise is seeded with ``eha_sim.seed + i``.

The loop is ``offline.simulate``'s over arrays, and it runs the very same code: the plant is
``model.etd_advance`` with per-run coefficients, the controller is ``controller.Controller``
built for the ``VECTOR`` backend (its laws, observer and flow estimator are the kernels the
scalar loop runs, ``eha_control.core.backend``), the noise is each run's ``SensorNoise``
stream, and the metrics are ``metrics.compute_metrics`` column by column.
``test/test_robust.py`` proves it: each column of a batch equals ``offline.simulate`` of that
parameter set and seed (x1 within 1e-9 m).  A diverged run is frozen where it left the
envelope (|x1| >= 1 m, non-finite, |x3| >= 10 Ps) and counted unstable.

Issue 14: ``sweep`` runs one-dimensional grids instead of the draws (``--sweep
NAME=LO:HI:STEP``: one plant factor off nominal, the same noise seed at every point), all in
one batch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from eha_control.core.backend import VECTOR
from eha_control.core.controller import Controller
from eha_control.analysis.loop import LoopTiming, run_loop
from eha_control.core.metrics import column_metrics
from eha_control.core.model import etd_advance, etd_matrices, stack_matrices
from eha_control.params import controller_config, reference_from
from eha_sim.config import plant_config

__all__ = ['DRAWN', 'BatchResult', 'draw_factors', 'parse_sweep', 'simulate_batch', 'summary',
           'sweep']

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


# --------------------------------------------------------------------------- the batch
class BatchPlant:
    """N plants on arrays for ``loop.run_loop``: ``model.etd_advance`` with per-run
    coefficients, each run's ``SensorNoise`` stream (drawn up front, the same normals), and
    a run that leaves the envelope frozen where it left it."""

    def __init__(self, pcs: list[Any], seeds: np.ndarray, n: int) -> None:
        pc0 = pcs[0]
        n_runs = len(pcs)
        dt = 1.0 / pc0.rate_hz
        substeps = max(1, math.ceil(dt / pc0.max_step - 1e-9))
        h = dt / substeps
        mats = stack_matrices([etd_matrices(pc.params, h) for pc in pcs])
        mod_w = 2.0 * math.pi * pc0.load.mod_freq_hz if pc0.load.case == 2 else 0.0
        self._advance = etd_advance.vector(
            mats['e'], mats['p1'], mats['p2'], mats['inv_m'], mats['valve_gain'], mats['Ps'],
            mats['d'], mats['h'], substeps, mod_w, pc0.stroke)
        self.mL = np.array([pc.load.mL for pc in pcs])
        self.ps = np.array([pc.params.Ps for pc in pcs])
        self.lim = pc0.i_max
        self.dt = dt
        self.x = np.repeat(np.asarray(pc0.x0, dtype=float)[:, None], n_runs, axis=1)  # (3, N)
        self.alive = np.ones(n_runs, dtype=bool)
        self.k = 0
        cfg = pc0.noise
        self.sigma = cfg.sigma
        self.noise = None
        if cfg.enabled:  # run i draws exactly what SensorNoise(seed_i) would
            self.noise = np.empty((3, n, n_runs))
            for i, seed in enumerate(seeds):
                self.noise[:, :, i] = np.random.default_rng(int(seed)).standard_normal((n, 3)).T

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sensors of every run at the current sample."""
        x1, x2, x3 = self.x
        if self.noise is None:
            return x1, x2, x3
        s, nz, k = self.sigma, self.noise, self.k
        return x1 + s[0] * nz[0, k], x2 + s[1] * nz[1, k], x3 + s[2] * nz[2, k]

    def advance(self, u: np.ndarray) -> None:
        """One sample period with ``u`` held (the runs that diverged stay where they were)."""
        alive = self.alive
        u = np.clip(np.where(alive, u, 0.0), -self.lim, self.lim)
        x1, x2, x3 = self.x
        new = np.array(self._advance(x1, x2, x3, u, self.k * self.dt, 0.0, self.mL))
        self.x = np.where(alive, new, self.x)
        self.k += 1

    def stop(self) -> bool:
        """Freeze the runs that left the envelope; True once none is left."""
        x1, _x2, x3 = self.x
        self.alive &= np.isfinite(x1) & (np.abs(x1) < 1.0) & (np.abs(x3) < 10.0 * self.ps)
        return not bool(np.any(self.alive))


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
    timing = LoopTiming.from_params(params, delay)
    cc = controller_config(ctl)
    if ctl.get('controller') == 'flatness':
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
    seeds = np.asarray(int(sim['seed']) + np.arange(n_runs) if seeds is None else seeds,
                       dtype=np.int64)
    reference = reference_from(params['eha_reference'])
    ctrl = Controller(cc, VECTOR, n_runs)
    n = int(round(duration * pc0.rate_hz)) + 1
    dt = 1.0 / pc0.rate_hz
    t = np.arange(n) * dt
    plant = BatchPlant(pcs, seeds, n)
    x1_hist, u_hist = np.full((n, n_runs), np.nan), np.full((n, n_runs), np.nan)
    x_hist = np.full((n, n_runs, 3), np.nan) if record else None
    ref_hist = np.array([reference.sample(tk)[0] for tk in t])

    def keep(k: int, _y: Any, uk: np.ndarray, _source: int) -> None:
        x1, x2, x3 = plant.x
        alive = plant.alive
        x1_hist[k] = np.where(alive, x1, np.nan)
        u_hist[k] = np.where(alive, uk, np.nan)
        if x_hist is not None:
            x_hist[k, :, 0], x_hist[k, :, 1], x_hist[k, :, 2] = x1, x2, x3

    with np.errstate(all='ignore'):
        run_loop(plant, ctrl, reference, timing, n, (pc0.params.A, cc.model.A), keep)
    cols = column_metrics(t=t, x1=x1_hist, x1d=ref_hist, u=u_hist,
                          i_max=min(cc.i_max, pc0.i_max),
                          position_limit=pc0.noise.position_range / 2.0, alive=plant.alive,
                          duration=duration)
    return BatchResult(
        factors={k_: np.asarray(v, dtype=float) for k_, v in factors.items()},
        seeds=seeds, rms_e1_m=cols['rms_e1_m'], max_abs_e1_m=cols['max_abs_e1_m'],
        peak_abs_u_A=cols['peak_abs_u_A'], rms_u_A=cols['rms_u_A'], stable=cols['stable'],
        t=t, x=x_hist, u=u_hist if record else None,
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


# --------------------------------------------------------------------------- the sweep
def parse_sweep(text: str, names: tuple[str, ...] = DRAWN) -> tuple[str, np.ndarray]:
    """``NAME=LO:HI:STEP`` -> (NAME, factors LO, LO + STEP, ..., HI) (HI included when on the grid).

    NAME is one of ``names`` (default ``DRAWN``); the factors multiply the file's value."""
    name, sep, rng = text.partition('=')
    parts = rng.split(':')
    if not sep or name not in names or len(parts) != 3:
        msg = (f'--sweep {text!r}: expected NAME=LO:HI:STEP with NAME one of '
               f'{", ".join(names)}, e.g. alpha=0.7:1.3:0.005')
        raise ValueError(msg)
    try:
        lo, hi, step = (float(v) for v in parts)
    except ValueError:
        msg = f'--sweep {text!r}: LO, HI and STEP must be numbers'
        raise ValueError(msg) from None
    if not (step > 0.0 and 0.0 < lo <= hi and math.isfinite(hi)):
        msg = f'--sweep {text!r}: need 0 < LO <= HI and STEP > 0'
        raise ValueError(msg)
    count = int(math.floor((hi - lo) / step + 1e-9)) + 1
    if count > 100_000:
        msg = f'--sweep {text!r}: {count} points is too many'
        raise ValueError(msg)
    return name, np.round(lo + step * np.arange(count), 12)


def sweep(params: dict[str, dict[str, Any]], grids: list[tuple[str, np.ndarray]],
          duration: float = 2.0, delay: int = 0, seed: int | None = None
          ) -> tuple[list[dict[str, Any]], BatchResult]:
    """One-dimensional grids, one parameter off nominal at a time, all in one batch.

    Every point runs with the same noise seed (``seed``, default ``eha_sim.seed``), so each
    point is ``eha sim`` with that one parameter scaled.  Returns one summary per grid
    (points, RMS e1 per point, the worst stable point, the unstable points) and the batch."""
    total = sum(len(g) for _, g in grids)
    factors = {n: np.ones(total) for n in dict.fromkeys(n for n, _ in grids)}
    at = 0
    for name, grid in grids:
        factors[name][at:at + len(grid)] = grid
        at += len(grid)
    noise_seed = int(params['eha_sim']['seed']) if seed is None else int(seed)
    res = simulate_batch(params, factors, duration, delay,
                         seeds=np.full(total, noise_seed, dtype=np.int64))
    out = []
    at = 0
    for name, grid in grids:
        sl = slice(at, at + len(grid))
        at += len(grid)
        rms, ok = res.rms_e1_m[sl], res.stable[sl] & np.isfinite(res.rms_e1_m[sl])
        entry: dict[str, Any] = {
            'param': name, 'points': len(grid), 'factors': [float(v) for v in grid],
            'rms_e1_m': [float(v) if np.isfinite(v) else None for v in rms],
            'stable': [bool(v) for v in ok], 'stable_fraction': float(np.mean(ok)),
            'unstable_factors': [float(v) for v in grid[~ok]], 'seed': noise_seed,
        }
        if np.any(ok):
            i = int(np.flatnonzero(ok)[int(np.argmax(rms[ok]))])
            entry['worst'] = {'factor': float(grid[i]), 'rms_e1_m': float(rms[i]),
                              'max_abs_e1_m': float(res.max_abs_e1_m[sl][i])}
            entry['median_rms_e1_m'] = float(np.median(rms[ok]))
        out.append(entry)
    return out, res
