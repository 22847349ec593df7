"""On-line estimate of the valve-flow gain theta — pure Python, no ROS.

The law of eq. (11) divides the wanted flow q by the *model's* gamma kv sqrt(Ps - sgn(u) x3).
If the real valve gain or supply pressure differ, the plant receives theta q instead of q:

    x3' = -alpha x2 - beta x3 + theta q_m,    q_m = gamma kv sqrt(Ps - sgn(u) x3) u   (model)

and since the feed-forward q_d ~ alpha x1d' carries the motion, a 20 % error in theta is a
20 % velocity error that the 20 rad/s position loop turns into ~1 mm.  ``FlowGainEstimator``
estimates theta and the controller divides by it (u = q / (theta_hat gamma kv sqrt(...)))
and predicts with it (the flow of the commands in flight is theta_hat q_m).

Regression.  Over one sample interval [k-1, k] the pressure equation integrates to

    (x3_k - x3_{k-1}) + T (beta x3 + alpha x2)_avg  =  theta Q_{k-1},  Q = T q_m(u_hold, x3_avg)

(trapezoid averages of the measured x2, x3; u_hold is the command that acted over the
interval: the oldest command in flight with delay compensation, else the previous one).  The
per-sample form is useless as it stands — 15 kPa of pressure noise against T q ~ 3 kPa of
flow — so both sides go through the same first-order filter F(z) = 1 / (1 - e^{-lambda T}
z^{-1}) (time constant 1/lambda, ``flow_adapt_filter``):

    Y_k = e^{-lambda T} Y_{k-1} + [left side],    Phi_k = e^{-lambda T} Phi_{k-1} + Q_{k-1}

The filter telescopes the pressure differences, so Y carries ~one sample of pressure noise
(15 kPa) while Phi grows to ~q / lambda (~1.5e8 Pa at 1 Hz, 15 mm): Y = theta Phi has a
noise-to-signal ratio ~1e-4.  Velocity enters through alpha x2 (measured, trapezoid
integrated), position not at all, so the 35 um position noise does not enter.

The trapezoid integral of x2 misses part of the 914 Hz ringing inside each interval (the
mode turns by ~330 degrees per sample); what is left after the filter is, to ~4e-4 of Phi,
proportional to the change of the commanded flow, c (Phi_k - Phi_{k-1}) (c ~ -0.12 samples
for this plant; it depends on the plant's hydraulic frequency, so it is estimated rather than
computed).  Left alone it biases theta_hat by ~0.5 % while the motion starts, which costs the
nominal case ~0.5 um RMS.  So the regression has two unknowns,

    Y = theta Phi + c (Phi_k - Phi_{k-1}),

solved by weighted recursive least squares (2 x 2 covariance P, started and capped at P_MAX;
weight |phi|^2 / (|phi|^2 + EXC_SQ), so the starts and reversals of the motion, where the
hydraulic ringing is large against the flow, count little) with forgetting at rate ``flow_adapt_rate`` in proportion to the excitation, and, in proportion to
its absence (w = Phi0^2 / (|phi|^2 + Phi0^2), Phi0 = 1 % of the largest flow / lambda),
leakage of theta_hat to 1, c to 0 and P at rate ``flow_adapt_leak``.  While moving the
leakage is ~0 and does not bias the estimate; at rest, where the regression is zero, it makes
every estimator state contract (eigenvalues 1 - leak T < 1), so ``eha check``, which
linearises at rest with the estimator's memory in the state (``state``), stays honest.

The estimate also absorbs a plant alpha differing from the model's (x2 = theta q / alpha_p),
and the Ps error only up to the +-1.5 % variation of sqrt(Ps_p - s x3) / sqrt(Ps - s x3) with
x3.  The pressure equation has no load term, so the estimator and the load observer of
eq. (18) (mechanical equation only) do not see each other's errors.

Issue 14, ``flow_adapt_regression: position`` (``PositionFlowEstimator``, the default).  The
regression above fails near 1 kHz.  The hydraulic mode (914 Hz nominal, 760-1100 Hz over
alpha, m x [0.7, 1.3]) turns by almost a full period per 1 ms sample, so the sampled x2
carries its ringing aliased to f_mode - 1 kHz.  With the mode at ~1 kHz (alpha x1.2, m x0.84)
a flow step q gives x2(t) = (q/alpha)(1 - cos wp t), which at the samples reads ~0 for the
first 1 / |wp T - 2 pi| samples: the trapezoid misses 36-48 % of the flow and theta_hat
settles 7-13 % off (the 1 kHz design's resonance band: 118 um at alpha x1.2; with the model
equal to the plant the loop tracks to 4 um without the estimator, 124 um with it).  Since
x2 = x1', the pressure equation integrates over [t_{k-1}, t_k] *exactly* to

    (x3_k - x3_{k-1}) + alpha (x1_k - x1_{k-1}) + beta int x3 dt  =  theta T q_m(u_hold)  (*)

with no sampled velocity in it: the position increment is the exact integral of x2, ringing
and all.  What remains approximate is beta int x3 ~ beta T (x3_{k-1} + x3_k)/2 (beta T =
2e-3) and the orifice root at the mean sampled pressure; k and b do not enter (*).  Both sides
go through the same filter F as above.  The position enters with weight alpha: 35 um of
position noise is 1.1 MPa in Y per sample, white, which the least squares average; but the
noise of the first sample (where Y starts) stays in every later Y_k as
-e^{-lambda T (k-1)} (alpha n1_0 + n3_0).  Unmodelled it biased the first ~50 ms by up to
30 % (20 um RMS e1 on the nominal plant for some noise seeds), so that transient is the second
regressor:

    Y = theta Phi + c psi,    psi_k = e^{-lambda T (k-1)}  (psi = 1 at the first update),

solved by the same weighted RLS (``POS_EXC_SQ``: below ~4 % of the largest flow the position
noise outweighs the flow), with the covariance started and capped at ``POS_P_MAX`` = 1e5
(theta may have to move by 40 % within ~50 ms: alpha x0.7 gives 1.43).  With the plant's
alpha_p and the model's alpha, theta_hat -> theta_p alpha / alpha_p up to the pressure-change
term F(dx3) (1e-3..3e-4 of Phi): the velocity gain the feed-forward alpha x1d' needs, so a
stiffness error is absorbed as a flow-gain error (alpha itself as a regressor is not
identifiable: its only separate signature is that same small term).  The controller uses
theta_hat clipped to [OUT_MIN, OUT_MAX] (the estimator keeps its own state unclipped).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from eha_control.core.backend import BACKEND, SCALAR, Backend, kernel, sel, sqrt
from eha_control.core.model import EHAParams

__all__ = ['FlowGainEstimator', 'OUT_MAX', 'OUT_MIN', 'POS_P_MAX', 'POS_STATE_EPS',
           'PositionFlowEstimator', 'STATE_EPS', 'THETA_MAX', 'THETA_MIN', 'flow_gain_update',
           'flow_position_update']

THETA_MIN, THETA_MAX = 0.25, 4.0
#: excitation floor (Phi0 / scale)^2 of the leakage: Phi0 = 1 % of (largest flow) / lambda
PHI0_SQ = 1e-4
#: covariance of theta_hat at the start and its cap (no wind-up while standing still)
P_MAX = 1.0e3
#: the nuisance regressor (Phi_k - Phi_{k-1}) is scaled up so both are ~1
G_SCALE = 20.0
C_MAX = 10.0
#: weighted least squares: a sample counts with weight |phi|^2 / (|phi|^2 + EXC_SQ), i.e. the
#: data below ~4 % of the largest flow (starting, reversing) count little; there the
#: hydraulic ringing is large against the flow and would throw theta_hat off (m x0.8: the
#: mode at ~1 kHz aliases to a few Hz; 20 um RMS e1 without this weighting, 11 um with it)
EXC_SQ = 1.6e-3

#: perturbation sizes of the entries of ``FlowGainEstimator.state`` (for ``eha check``)
STATE_EPS = (1e-6, 1e-4, 1.0, 1.0, 1e-6, 1e-6, 1e-6, 1e-5, 1.0, 1e-7)

# --- the position regression (issue 14, ``PositionFlowEstimator``) ---
#: the theta_hat the controller uses (the estimator's own state stays in THETA_MIN..MAX)
OUT_MIN, OUT_MAX = 0.5, 2.0
#: covariance at the start and its cap; prior std of theta ~ sqrt(P) * (noise / scale)
POS_P_MAX = 1.0e5
#: weighted least squares: below ~4 % of the largest flow (starting, reversing, standing still)
#: the 1.1 MPa of position noise in Y outweighs the flow; unweighted, those samples walk
#: theta_hat off by +-15 % during 0.2 s at rest
POS_EXC_SQ = 1.6e-3
#: perturbation sizes of the entries of ``PositionFlowEstimator.state`` (for ``eha check``)
POS_STATE_EPS = (1e-6, 1e-6, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-7, 1.0, 1e-7, 1e-6)


@kernel
def rls2(sigma: float, lam: float, p_max: float) -> Callable[..., tuple[Any, ...]]:
    """The two-parameter recursive least-squares step both flow regressions share: leakage
    ``sigma`` towards theta = 1, c = 0 in proportion to ``w_rest`` (1 standing still),
    forgetting ``lam`` while moving, the covariance capped at ``p_max``."""

    def step(theta: Any, c: Any, p11: Any, p12: Any, p22: Any, f1: Any, f2: Any, y: Any,
             w_rest: Any) -> tuple[Any, ...]:
        """Regressors (f1, f2), output y (weighted by excitation): (theta, c, P11, P12,
        P22), each clamped."""
        a1, a2 = p11 * f1 + p12 * f2, p12 * f1 + p22 * f2
        den = 1.0 + f1 * a1 + f2 * a2
        k1, k2 = a1 / den, a2 / den
        e = y - theta * f1 - c * f2
        th = theta + k1 * e - sigma * (theta - 1.0) * w_rest
        cc = c + k2 * e - sigma * c * w_rest
        # covariance update; forgetting in proportion to excitation, decay at rest
        g = (1.0 + lam * (1.0 - w_rest)) * (1.0 - sigma * w_rest)
        P11 = (p11 - k1 * a1) * g
        P11 = sel(P11 < p_max, P11, p_max)  # min(p_max, .), NaN -> p_max alike
        P12 = (p12 - k1 * a2) * g
        P22 = (p22 - k2 * a2) * g
        P22 = sel(P22 < p_max, P22, p_max)
        lim = 0.99 * sqrt(P11 * P22)
        P12 = sel(P12 > lim, lim, sel(P12 < -lim, -lim, P12))
        theta = sel(th < THETA_MIN, THETA_MIN, sel(th > THETA_MAX, THETA_MAX, th))
        c = sel(cc > C_MAX, C_MAX, sel(cc < -C_MAX, -C_MAX, cc))
        return theta, c, P11, P12, P22

    return step


@kernel
def flow_gain_update(model: EHAParams, dt: float, scale: float, decay: float, lam: float,
                     sigma: float) -> Callable[..., Any]:
    """``update(state, u, y2, y3) -> state``: one sample of the regression of the module doc.

    ``state`` = (theta_hat, c, Y, Phi, P11, P12, P22, x2 and x3 of the previous sample);
    ``u`` is the command that acted over the interval just ended."""
    alpha, beta, ps, vg = model.alpha, model.beta, model.Ps, model.valve_gain
    rls2_step = rls2.build(BACKEND, sigma, lam, P_MAX)

    def update(state: tuple[Any, ...], u: Any, y2: Any, y3: Any) -> tuple[Any, ...]:
        theta, c, Y, Phi, p11, p12, p22, x2p, x3p = state
        x3a = 0.5 * (x3p + y3)
        lhs = (y3 - x3p) + dt * (beta * x3a + alpha * 0.5 * (x2p + y2))
        arg = ps - sel(u >= 0.0, x3a, -x3a)
        q = sel(arg > 0.0, dt * vg * sqrt(arg) * u, 0.0)
        Y = decay * Y + lhs
        phi_prev = Phi
        Phi = decay * phi_prev + q
        f1 = Phi / scale
        f2 = (Phi - phi_prev) / scale * G_SCALE
        y = Y / scale
        ex = f1 * f1 + f2 * f2
        wd = sqrt(ex / (ex + EXC_SQ))  # excitation weighting of the regression
        f1, f2, y = f1 * wd, f2 * wd, y * wd
        w_rest = PHI0_SQ / (ex + PHI0_SQ)  # 1 standing still, ~0 while moving
        theta, c, P11, P12, P22 = rls2_step(theta, c, p11, p12, p22, f1, f2, y, w_rest)
        return theta, c, Y, Phi, P11, P12, P22, y2, y3

    return update


class FlowGainEstimator:
    """theta_hat from the filtered pressure-equation regression (see the module docstring).

    Floats, or arrays of runs with ``backend=VECTOR`` (``n`` runs)."""

    #: perturbation sizes of the entries of ``state`` (for ``eha check``)
    STATE_EPS = STATE_EPS

    def __init__(self, model: EHAParams, dt: float, rate: float, filt: float, leak: float,
                 i_max: float, backend: Backend = SCALAR, n: int | None = None) -> None:
        if not (rate > 0.0 and filt > 0.0 and leak >= 0.0 and dt > 0.0):
            msg = f'flow_adapt needs rate > 0, filter > 0, leak >= 0; got {rate}, {filt}, {leak}'
            raise ValueError(msg)
        self.p = model
        self.dt = dt
        self.lam = min(1.0, rate * dt)  #: forgetting 1 - lambda_f per sample (when excited)
        self.sigma = min(1.0, leak * dt)
        self.decay = math.exp(-filt * dt)
        #: regressor scale: Phi / scale is ~1 at the largest flow
        self.scale = model.valve_gain * math.sqrt(model.Ps) * i_max / filt
        self._update = flow_gain_update.build(backend, model, dt, self.scale, self.decay,
                                              self.lam, self.sigma)
        self._n = n
        self._backend = backend
        self.reset()

    def reset(self) -> None:
        """theta_hat = 1, empty filters, covariance at its cap; the next sample only primes."""
        def f(value: float) -> Any:
            return self._backend.full(self._n, value)

        self._state: tuple[Any, ...] = (f(1.0), f(0.0), f(0.0), f(0.0), f(P_MAX), f(0.0),
                                        f(P_MAX), f(0.0), f(0.0))
        self.u_hold: Any = f(0.0)
        self._primed = False

    @property
    def state(self) -> tuple[Any, ...]:
        """(theta_hat, c, Y, Phi, P11, P12, P22, x2 and x3 of the previous sample, command
        over the interval)."""
        return (*self._state, self.u_hold)

    @property
    def theta(self) -> Any:
        """The current estimate theta_hat."""
        return self._state[0]

    def set_state(self, values: tuple[float, ...] | list[float]) -> None:
        """Set the estimator's memory (``state``'s order); the next sample updates it."""
        *head, u = (float(v) for v in values)
        self._state, self.u_hold = tuple(head), u
        self._primed = True

    def update(self, y2: Any, y3: Any) -> Any:
        """Take the measured x2, x3 at sample k; return theta_hat to use at k."""
        if self._primed:
            s = self._state = self._update(self._state, self.u_hold, y2, y3)
        else:
            s = self._state = (*self._state[:7], y2, y3)
            self._primed = True
        return s[0]

    def hold(self, u: Any) -> None:
        """Record the command that acts over the coming interval [k, k+1)."""
        self.u_hold = u

    def step(self, u: Any, y1: Any, y2: Any, y3: Any) -> Any:
        """``hold(u)`` (the command over the interval just ended), then ``update`` with the
        measured sample: theta_hat to use at it (``Controller.observe``'s one call)."""
        self.u_hold = u
        return self.update(y2, y3)



@kernel
def flow_position_update(model: EHAParams, dt: float, scale: float, decay: float, lam: float,
                         sigma: float) -> Callable[..., Any]:
    """``update(state, u, y1, y3) -> state``: one sample of the position regression (*) of the
    module doc (issue 14).

    ``state`` = (theta_hat, c, Y, Phi, P11, P12, P22, x1 and x3 of the previous sample, psi,
    theta_hat clipped to [OUT_MIN, OUT_MAX]); ``u`` is the command over the interval just
    ended."""
    alpha, beta, ps, vg = model.alpha, model.beta, model.Ps, model.valve_gain
    rls2_step = rls2.build(BACKEND, sigma, lam, POS_P_MAX)

    def update(state: tuple[Any, ...], u: Any, y1: Any, y3: Any) -> tuple[Any, ...]:
        theta, c, Y, Phi, p11, p12, p22, x1p, x3p, psi, _out = state
        x3a = 0.5 * (x3p + y3)
        lhs = (y3 - x3p) + alpha * (y1 - x1p) + dt * beta * x3a  # (*)
        arg = ps - sel(u >= 0.0, x3a, -x3a)
        q = sel(arg > 0.0, dt * vg * sqrt(arg) * u, 0.0)
        Y = decay * Y + lhs
        Phi = decay * Phi + q
        psi = decay * psi
        f1 = Phi / scale
        y = Y / scale
        ex = f1 * f1
        wd = sqrt(ex / (ex + POS_EXC_SQ))  # excitation weighting of the regression
        f1w, f2, y = f1 * wd, psi * wd, y * wd
        w_rest = PHI0_SQ / (ex + PHI0_SQ)  # 1 standing still, ~0 while moving
        theta, c, P11, P12, P22 = rls2_step(theta, c, p11, p12, p22, f1w, f2, y, w_rest)
        out = sel(theta < OUT_MIN, OUT_MIN, sel(theta > OUT_MAX, OUT_MAX, theta))
        return theta, c, Y, Phi, P11, P12, P22, y1, y3, psi, out

    return update


class PositionFlowEstimator:
    """theta_hat from the exact position-increment regression (issue 14, module doc).

    The interface of ``FlowGainEstimator``, except that ``update`` takes the measured position
    too (``update(y1, y2, y3)``, y2 unused) and returns theta_hat clipped to [OUT_MIN,
    OUT_MAX]; floats, or arrays of ``n`` runs with ``backend=VECTOR``."""

    #: perturbation sizes of the entries of ``state`` (for ``eha check``)
    STATE_EPS = POS_STATE_EPS

    def __init__(self, model: EHAParams, dt: float, rate: float, filt: float, leak: float,
                 i_max: float, backend: Backend = SCALAR, n: int | None = None) -> None:
        if not (rate > 0.0 and filt > 0.0 and leak >= 0.0 and dt > 0.0):
            msg = f'flow_adapt needs rate > 0, filter > 0, leak >= 0; got {rate}, {filt}, {leak}'
            raise ValueError(msg)
        self.p = model
        self.dt = dt
        self.lam = min(1.0, rate * dt)  #: forgetting per sample (when excited)
        self.sigma = min(1.0, leak * dt)
        self.decay = math.exp(-filt * dt)
        #: regressor scale: Phi / scale is ~1 at the largest flow
        self.scale = model.valve_gain * math.sqrt(model.Ps) * i_max / filt
        self._update = flow_position_update.build(backend, model, dt, self.scale, self.decay,
                                                  self.lam, self.sigma)
        self._n = n
        self._backend = backend
        self.reset()

    def reset(self) -> None:
        """theta_hat = 1, empty filters, covariance at its cap, psi such that the first update
        makes it 1; the next sample only primes."""
        def f(value: float) -> Any:
            return self._backend.full(self._n, value)

        self._state: tuple[Any, ...] = (f(1.0), f(0.0), f(0.0), f(0.0), f(POS_P_MAX), f(0.0),
                                        f(POS_P_MAX), f(0.0), f(0.0), f(1.0 / self.decay),
                                        f(1.0))
        self.u_hold: Any = f(0.0)
        self._primed = False

    @property
    def state(self) -> tuple[Any, ...]:
        """(theta_hat, c, Y, Phi, P11, P12, P22, x1 and x3 of the previous sample, command
        over the interval, psi)."""
        s = self._state
        return (*s[:9], self.u_hold, s[9])

    @property
    def theta(self) -> Any:
        """The estimator's own theta_hat (unclipped)."""
        return self._state[0]

    @property
    def theta_out(self) -> Any:
        """theta_hat as the controller uses it (clipped to [OUT_MIN, OUT_MAX])."""
        return self._state[10]

    @property
    def c(self) -> Any:
        """The coefficient of the start transient psi."""
        return self._state[1]

    def set_state(self, values: tuple[float, ...] | list[float]) -> None:
        """Set the estimator's memory (``state``'s order); the next sample updates it."""
        v = [float(x) for x in values]
        th = v[0]
        out = OUT_MIN if th < OUT_MIN else (OUT_MAX if th > OUT_MAX else th)
        self._state, self.u_hold = (*v[:9], v[10], out), v[9]
        self._primed = True

    def update(self, y1: Any, y2: Any, y3: Any) -> Any:
        """Take the measured state at sample k; return theta_hat (clipped) to use at k."""
        if self._primed:
            s = self._state = self._update(self._state, self.u_hold, y1, y3)
        else:
            s = self._state = (*self._state[:7], y1, y3, *self._state[9:])
            self._primed = True
        return s[10]

    def hold(self, u: Any) -> None:
        """Record the command that acts over the coming interval [k, k+1)."""
        self.u_hold = u

    def step(self, u: Any, y1: Any, y2: Any, y3: Any) -> Any:
        """``hold(u)`` (the command over the interval just ended), then ``update``."""
        self.u_hold = u
        return self.update(y1, y2, y3)
