"""EHA model of Suh & Kim (2020), eq. (1)-(7), in SI units — pure Python/NumPy, no ROS.

State ``x = [x1, x2, x3]``: piston position [m], velocity [m/s], load pressure [Pa].
Input ``u``: servo-valve current [A].

    x1' = x2
    x2' = (-k x1 - b x2 + A x3 - tau_L) / m
    x3' = -alpha x2 - beta x3 + gamma kv sqrt(Ps - sgn(u) x3) u

The paper lists ``gamma = 7.1693e9`` and ``kv = 1.3333e-5 m/mA``; the valve term needs their
product (the listed gamma alone would need ~1e-4 mA of current).  Here ``kv`` is in m/A
(1.3333e-2), so ``u`` is in amperes and the flow term is numerically the paper's.  The paper
gives no supply pressure; ``Ps = 10 MPa`` is assumed (peak current ~10 mA in case 1).

The hydraulic mode sqrt(alpha A / m) ~ 5.7e3 rad/s (914 Hz) makes the model stiff, so it is
integrated with an exponential integrator (ETDRK2, Cox & Matthews 2002): the linear part
exactly, the two smooth nonlinear terms (valve orifice root and the load) to second order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from eha_control.core.backend import SCALAR, Backend, kernel, sel, sin, sqrt

__all__ = [
    'EHAParams',
    'ETDIntegrator',
    'EtdMatrices',
    'etd_advance',
    'etd_matrices',
    'expm',
    'linear_matrix',
    'orifice_root',
    'rhs',
    'rk4_step',
    'sgn',
    'stack_matrices',
]


@dataclass(frozen=True)
class EHAParams:
    """Physical parameters, named after the paper's symbols (SI units)."""

    m: float = 0.5  #: piston (+ load) mass [kg]
    A: float = 5.058e-4  #: piston area [m^2]
    k: float = 0.0  #: load spring constant [N/m]
    b: float = 0.0  #: viscous damping [N s/m]
    alpha: float = 3.2569e10  #: 4 beta_e A / V_t [Pa/m]
    beta: float = 2.1456  #: 4 beta_e C_tl / V_t [1/s]
    gamma: float = 7.1693e9  #: 4 beta_e C_d w / (V_t sqrt(rho)) [Pa^0.5/(m s)]
    kv: float = 1.3333e-2  #: valve spool gain [m/A] (paper: 1.3333e-5 m/mA)
    Ps: float = 1.0e7  #: supply pressure [Pa] (assumed; not given in the paper)
    d: float = 62.8319  #: load angular factor in tau_L = mL sin(d x1) [rad/m]

    @property
    def valve_gain(self) -> float:
        """gamma * kv: pressure rate per (ampere * sqrt(Pa)) [Pa^0.5/(A s)]."""
        return self.gamma * self.kv

    @property
    def hydraulic_frequency(self) -> float:
        """Undamped hydraulic natural frequency sqrt(alpha A / m + k / m) [rad/s]."""
        return math.sqrt((self.alpha * self.A + self.k) / self.m)

    def scaled(self, **factors: float) -> EHAParams:
        """A copy with the named parameters multiplied by the given factors."""
        names = {f.name for f in fields(self)}
        for name in factors:
            if name not in names:
                msg = f'unknown EHA parameter {name!r}; known: {sorted(names)}'
                raise KeyError(msg)
        return replace(self, **{n: getattr(self, n) * f for n, f in factors.items()})


def sgn(value: float) -> float:
    """Sign with sgn(0) = +1 (the valve orifice must have one side open)."""
    return -1.0 if value < 0.0 else 1.0


def orifice_root(p: EHAParams, x3: float, sign_u: float) -> float:
    """sqrt(Ps - sgn(u) x3), clamped at 0 when the load pressure reaches the supply."""
    arg = p.Ps - sign_u * x3
    return math.sqrt(arg) if arg > 0.0 else 0.0


def rhs(t: float, x: np.ndarray, u: float, p: EHAParams, tau_l: float) -> np.ndarray:
    """dx/dt of eq. (6) for a given load force ``tau_l`` [N] (reference implementation)."""
    x1, x2, x3 = float(x[0]), float(x[1]), float(x[2])
    dx2 = (-p.k * x1 - p.b * x2 + p.A * x3 - tau_l) / p.m
    dx3 = -p.alpha * x2 - p.beta * x3 + p.valve_gain * orifice_root(p, x3, sgn(u)) * u
    return np.array([x2, dx2, dx3])


def rk4_step(
    f: Callable[[float, np.ndarray], np.ndarray], t: float, x: np.ndarray, h: float
) -> np.ndarray:
    """One classical Runge-Kutta step of ``x' = f(t, x)``."""
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def linear_matrix(p: EHAParams) -> np.ndarray:
    """The linear part L of eq. (6): x' = L x + [0, -tau_L/m, valve flow]."""
    return np.array(
        [
            [0.0, 1.0, 0.0],
            [-p.k / p.m, -p.b / p.m, p.A / p.m],
            [0.0, -p.alpha, -p.beta],
        ]
    )


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (no SciPy needed)."""
    a = np.asarray(a, dtype=float)
    norm = float(np.max(np.sum(np.abs(a), axis=1))) if a.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = a / (2.0**squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for i in range(1, 30):
        term = term @ scaled / i
        result = result + term
        if float(np.max(np.abs(term))) < 1e-18 * max(1.0, float(np.max(np.abs(result)))):
            break
    for _ in range(squarings):
        result = result @ result
    return result


@dataclass(frozen=True)
class EtdMatrices:
    """ETDRK2 coefficients of one (params, h): e^{Lh} and columns 1, 2 of h phi1, h phi2."""

    e: tuple[tuple[float, float, float], ...]  #: e^{Lh}, 3 x 3
    p1: tuple[tuple[float, float], ...]  #: h phi1(Lh), columns 1 and 2 (N[0] == 0), 3 x 2
    p2: tuple[tuple[float, float], ...]  #: h phi2(Lh), columns 1 and 2, 3 x 2
    inv_m: float
    valve_gain: float
    Ps: float
    d: float
    h: float


def etd_matrices(p: EHAParams, h: float) -> EtdMatrices:
    """The coefficients of ``etd_advance`` for step ``h``, from one 9 x 9 exponential."""
    if not h > 0.0:
        msg = f'integration step must be > 0 s, got {h!r}'
        raise ValueError(msg)
    big = np.zeros((9, 9))
    big[0:3, 0:3] = linear_matrix(p) * h
    big[0:3, 3:6] = np.eye(3) * h
    big[3:6, 6:9] = np.eye(3) * h
    ex = expm(big)
    phi0 = ex[0:3, 0:3]  # e^{Lh}
    hphi1 = ex[0:3, 3:6]  # h phi1(Lh)
    hphi2 = ex[0:3, 6:9] / h  # h phi2(Lh)
    return EtdMatrices(
        e=tuple(tuple(float(v) for v in row) for row in phi0),
        p1=tuple((float(hphi1[i, 1]), float(hphi1[i, 2])) for i in range(3)),
        p2=tuple((float(hphi2[i, 1]), float(hphi2[i, 2])) for i in range(3)),
        inv_m=1.0 / p.m, valve_gain=p.valve_gain, Ps=p.Ps, d=p.d, h=h)


def stack_matrices(mats: Sequence[EtdMatrices]) -> dict[str, Any]:
    """Per-run coefficients as arrays of shape (N,) (``etd_advance.vector``'s constants)."""
    def col(get: Callable[[EtdMatrices], float]) -> np.ndarray:
        return np.array([get(m) for m in mats], dtype=float)

    return {
        'e': tuple(tuple(col(lambda m, i=i, j=j: m.e[i][j]) for j in range(3)) for i in range(3)),
        'p1': tuple(tuple(col(lambda m, i=i, j=j: m.p1[i][j]) for j in range(2))
                    for i in range(3)),
        'p2': tuple(tuple(col(lambda m, i=i, j=j: m.p2[i][j]) for j in range(2))
                    for i in range(3)),
        'inv_m': col(lambda m: m.inv_m), 'valve_gain': col(lambda m: m.valve_gain),
        'Ps': col(lambda m: m.Ps), 'd': float(mats[0].d), 'h': float(mats[0].h),
    }


@kernel
def etd_advance(e: Any, p1: Any, p2: Any, inv_m: Any, valve_gain: Any, Ps: Any, d: float,
                h: float, substeps: int = 1, mod_w: float = 0.0, stroke: float = 0.0
                ) -> Callable[..., Any]:
    """ETDRK2 (Cox & Matthews 2002, eq. 22) over ``substeps`` steps of ``h``, current held.

    x' = L x + N(t, x) with N = [0, -tau_L / m, gamma kv sqrt(Ps - sgn(u) x3) u] and the load
    tau_L = bias + a(t) sin(d x1), a(t) = amp, or amp (1 + sin(mod_w t)) when ``mod_w`` != 0
    (load case 2).  One step:

        a      = e^{Lh} x + h phi1(Lh) N(t, x)
        x_next = a + h phi2(Lh) (N(t + h, a) - N(t, x))

    ``advance(x1, x2, x3, u, t0, bias, amp) -> (x1, x2, x3)``, the orifice root clamped at 0
    where the load pressure reaches the supply.  With ``stroke`` > 0 the cylinder has end
    stops at +-stroke: a piston that reaches one stops there (inelastic contact: x1 clamped,
    an outward velocity zeroed after each step; the pressure goes on building).  The plant (its own parameters, the true
    load), the controller's prediction (the model, mL_hat) and the batch (arrays of runs) all
    step through this one kernel.
    """
    (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = e
    (p00, p01), (p10, p11), (p20, p21) = p1
    (q00, q01), (q10, q11), (q20, q21) = p2
    g, ps = valve_gain, Ps
    modulated = mod_w != 0.0
    stops = stroke > 0.0
    steps = range(substeps)

    def advance(x1: Any, x2: Any, x3: Any, u: Any, t0: float, bias: Any, amp: Any
                ) -> tuple[Any, Any, Any]:
        s = sel(u < 0.0, -1.0, 1.0)
        a0 = a1 = amp
        for i in steps:
            if modulated:
                t = t0 + i * h
                a0 = amp * (1.0 + sin(mod_w * t))
                a1 = amp * (1.0 + sin(mod_w * (t + h)))
            n2 = -(bias + a0 * sin(d * x1)) * inv_m
            arg = ps - s * x3
            n3 = sel(arg > 0.0, g * sqrt(arg) * u, 0.0)
            y1 = e00 * x1 + e01 * x2 + e02 * x3 + p00 * n2 + p01 * n3
            y2 = e10 * x1 + e11 * x2 + e12 * x3 + p10 * n2 + p11 * n3
            y3 = e20 * x1 + e21 * x2 + e22 * x3 + p20 * n2 + p21 * n3
            d2 = -(bias + a1 * sin(d * y1)) * inv_m - n2
            arg = ps - s * y3
            d3 = sel(arg > 0.0, g * sqrt(arg) * u, 0.0) - n3
            x1 = y1 + q00 * d2 + q01 * d3
            x2 = y2 + q10 * d2 + q11 * d3
            x3 = y3 + q20 * d2 + q21 * d3
            if stops:
                high, low = x1 > stroke, x1 < -stroke
                x2 = sel(high, sel(x2 > 0.0, 0.0, x2), sel(low, sel(x2 < 0.0, 0.0, x2), x2))
                x1 = sel(high, stroke, sel(low, -stroke, x1))
        return x1, x2, x3

    return advance


class ETDIntegrator:
    """``etd_advance`` for one parameter set and step ``h`` (floats): the plant's integrator.

    ``step(x1, x2, x3, u, bias=0, amp=0)``: one step of ``h`` with tau_L = bias + amp sin(d x1).
    """

    def __init__(self, p: EHAParams, h: float) -> None:
        self.p = p
        self.h = h
        self.matrices = etd_matrices(p, h)
        self._step = self.build(SCALAR)

    def build(self, backend: Backend, substeps: int = 1, mod_w: float = 0.0,
              stroke: float = 0.0) -> Any:
        """``etd_advance`` over these matrices for ``backend``."""
        m = self.matrices
        return etd_advance.build(backend, m.e, m.p1, m.p2, m.inv_m, m.valve_gain, m.Ps, m.d,
                                 m.h, substeps, mod_w, stroke)

    def step(self, x1: float, x2: float, x3: float, u: float, bias: float = 0.0,
             amp: float = 0.0) -> tuple[float, float, float]:
        """One step of ``h`` from t = 0 with tau_L = bias + amp sin(d x1)."""
        return self._step(x1, x2, x3, u, 0.0, bias, amp)
