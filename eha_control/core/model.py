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
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np

__all__ = [
    'EHAParams',
    'ETDIntegrator',
    'expm',
    'linear_matrix',
    'orifice_root',
    'rhs',
    'rk4_step',
    'sgn',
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


class ETDIntegrator:
    """Exponential time differencing RK2 for x' = L x + N(t, x) with a fixed step ``h``.

    ``N`` has only two non-zero entries: ``n2 = -tau_L(t, x1) / m`` and
    ``n3 = gamma kv sqrt(Ps - sgn(u) x3) u``.  Step (Cox & Matthews 2002, eq. 22):

        a      = e^{Lh} x + h phi1(Lh) N(t, x)
        x_next = a + h phi2(Lh) (N(t + h, a) - N(t, x))

    The matrices are computed once per (params, h) from one 9x9 exponential.  The step is
    written with plain floats: at this size that is several times faster than NumPy.
    """

    def __init__(self, p: EHAParams, h: float) -> None:
        if not h > 0.0:
            msg = f'integration step must be > 0 s, got {h!r}'
            raise ValueError(msg)
        self.p = p
        self.h = h
        lin = linear_matrix(p)
        big = np.zeros((9, 9))
        big[0:3, 0:3] = lin * h
        big[0:3, 3:6] = np.eye(3) * h
        big[3:6, 6:9] = np.eye(3) * h
        e = expm(big)
        phi0 = e[0:3, 0:3]  # e^{Lh}
        hphi1 = e[0:3, 3:6]  # h phi1(Lh)
        hphi2 = e[0:3, 6:9] / h  # h phi2(Lh)
        self._e = tuple(tuple(float(v) for v in row) for row in phi0)
        # only columns 1 and 2 of the phi matrices act on N (N[0] == 0)
        self._p1 = tuple((float(hphi1[i, 1]), float(hphi1[i, 2])) for i in range(3))
        self._p2 = tuple((float(hphi2[i, 1]), float(hphi2[i, 2])) for i in range(3))
        self._inv_m = 1.0 / p.m
        self._g = p.valve_gain
        self._ps = p.Ps
        #: the same coefficients flat, for ``step_sine_load`` (one unpack, no nested indexing)
        self._flat = (*self._e[0], *self._e[1], *self._e[2], *self._p1[0], *self._p1[1],
                      *self._p1[2], *self._p2[0], *self._p2[1], *self._p2[2],
                      self._inv_m, self._g, self._ps)

    def _n3(self, x3: float, u: float, s: float) -> float:
        arg = self._ps - s * x3
        return self._g * math.sqrt(arg) * u if arg > 0.0 else 0.0

    def step(
        self,
        t: float,
        x1: float,
        x2: float,
        x3: float,
        u: float,
        tau_l: Callable[[float, float], float],
    ) -> tuple[float, float, float]:
        """Advance one step ``h`` with a constant current ``u`` and load ``tau_l(t, x1)``."""
        e, p1, p2 = self._e, self._p1, self._p2
        s = -1.0 if u < 0.0 else 1.0
        n2 = -tau_l(t, x1) * self._inv_m
        n3 = self._n3(x3, u, s)
        a1 = e[0][0] * x1 + e[0][1] * x2 + e[0][2] * x3 + p1[0][0] * n2 + p1[0][1] * n3
        a2 = e[1][0] * x1 + e[1][1] * x2 + e[1][2] * x3 + p1[1][0] * n2 + p1[1][1] * n3
        a3 = e[2][0] * x1 + e[2][1] * x2 + e[2][2] * x3 + p1[2][0] * n2 + p1[2][1] * n3
        d2 = -tau_l(t + self.h, a1) * self._inv_m - n2
        d3 = self._n3(a3, u, s) - n3
        return (
            a1 + p2[0][0] * d2 + p2[0][1] * d3,
            a2 + p2[1][0] * d2 + p2[1][1] * d3,
            a3 + p2[2][0] * d2 + p2[2][1] * d3,
        )

    def step_sine_load(self, x1: float, x2: float, x3: float, u: float, mL: float, d: float
                       ) -> tuple[float, float, float]:
        """``step`` with the load tau_L = mL sin(d x1) written in (the controller's predictor):
        the same operations in the same order, so the same result to the bit, without the
        callback and the nested look-ups."""
        (e00, e01, e02, e10, e11, e12, e20, e21, e22, p00, p01, p10, p11, p20, p21,
         q00, q01, q10, q11, q20, q21, inv_m, g, ps) = self._flat
        sin = math.sin
        s = -1.0 if u < 0.0 else 1.0
        n2 = -(mL * sin(d * x1)) * inv_m
        arg = ps - s * x3
        n3 = g * math.sqrt(arg) * u if arg > 0.0 else 0.0
        a1 = e00 * x1 + e01 * x2 + e02 * x3 + p00 * n2 + p01 * n3
        a2 = e10 * x1 + e11 * x2 + e12 * x3 + p10 * n2 + p11 * n3
        a3 = e20 * x1 + e21 * x2 + e22 * x3 + p20 * n2 + p21 * n3
        d2 = -(mL * sin(d * a1)) * inv_m - n2
        arg = ps - s * a3
        d3 = (g * math.sqrt(arg) * u if arg > 0.0 else 0.0) - n3
        return (a1 + q00 * d2 + q01 * d3, a2 + q10 * d2 + q11 * d3, a3 + q20 * d2 + q21 * d3)
