"""The parameter schema: one ``Spec`` per parameter of every node, and ``check``.

Each parameter of the ``eha_sim``, ``eha_controller`` and ``eha_reference`` sections has one
``Spec`` here (type, default, allowed range, description, unit); the ROS nodes turn the same
specs into ``ParameterDescriptor``s (``eha_control.ros.parameters``) and guard live changes
with the same ``check``.  Pure Python: no rclpy import.

The defaults are the shipped design, the stable 1 kHz loop of ``config/eha.yaml`` (discrete
pole placement, one sample of delay compensated, valve-flow gain estimate on): a node started
without a params file, or with a file that leaves a value out, runs that design.  Every value
``config/eha.yaml`` writes equals its default here (test_params_defaults.py keeps the two
together); the paper's gains live only in ``config/paper.yaml``, which states every value.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Any

from eha_control.core.model import EHAParams
from eha_control.params.node_local import NODE_LOCAL

__all__ = ['INF', 'NODES', 'NODE_CUTOFF', 'PACKAGE_NODES', 'ParamError', 'ROS_STANDARD', 'SCHEMA',
           'SECTION_OF', 'Spec', 'check', 'closest', 'defaults', 'node_local_spec']

#: the nodes whose parameters are in the shared schema (``SCHEMA``)
NODES = ('eha_sim', 'eha_controller', 'eha_reference')
#: every node of this package that reads a section of a params file (``eha_composed`` holds
#: eha_reference, eha_controller and eha_sim under their own names; ``eha run --plant
#: emulator`` renames the driver eha_sim)
PACKAGE_NODES = ('eha_sim', 'eha_controller', 'eha_reference', 'eha_driver', 'eha_recorder')
#: a node whose section is checked against another node's schema: the driver is a plant node
SECTION_OF = {'eha_driver': 'eha_sim'}
#: how alike (difflib ratio) a name must be to a node's to be called a typo of it
NODE_CUTOFF = 0.75
INF = math.inf
#: parameters every rclpy node has (a params file may set them)
ROS_STANDARD = ('use_sim_time', 'start_type_description_service')


class ParamError(ValueError):
    """A parameter is unknown, of the wrong type, or out of its allowed range."""


@dataclass(frozen=True)
class Spec:
    type: type
    default: Any
    description: str
    unit: str = ''
    lo: float = -INF
    hi: float = INF
    lo_open: bool = False  #: the lower bound itself is not allowed
    choices: tuple[Any, ...] = ()
    odd: bool = False
    read_only: bool = False

    def range_text(self) -> str:
        if self.choices:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        if self.type is bool:
            return 'true or false'
        if self.type is str:
            return 'a non-empty string'
        if self.type is list:
            return 'a list of strings'
        left = '(' if self.lo_open else '['
        lo = '-inf' if self.lo == -INF else f'{self.lo:g}'
        hi = 'inf' if self.hi == INF else f'{self.hi:g}'
        kind = 'odd integer' if self.odd else ('integer' if self.type is int else 'float')
        return f'{kind} in {left}{lo}, {hi}]'


def _f(default: float, desc: str, unit: str = '', lo: float = -INF, hi: float = INF,
       lo_open: bool = False, read_only: bool = False) -> Spec:
    return Spec(float, default, desc, unit, lo, hi, lo_open, read_only=read_only)


def _pos(default: float, desc: str, unit: str = '', hi: float = INF) -> Spec:
    return _f(default, desc, unit, 0.0, hi, lo_open=True)


def _nonneg(default: float, desc: str, unit: str = '', hi: float = INF) -> Spec:
    return _f(default, desc, unit, 0.0, hi)


_NOMINAL = EHAParams()


def _model_specs(whose: str) -> dict[str, Spec]:
    return {
        'm': _pos(_NOMINAL.m, f'{whose} moving mass m', 'kg'),
        'A': _pos(_NOMINAL.A, f'{whose} piston area A', 'm^2'),
        'k': _nonneg(_NOMINAL.k, f'{whose} load spring constant k', 'N/m'),
        'b': _nonneg(_NOMINAL.b, f'{whose} viscous damping b', 'N s/m'),
        'alpha': _pos(_NOMINAL.alpha, f'{whose} alpha = 4 beta_e A / V_t', 'Pa/m'),
        'beta': _nonneg(_NOMINAL.beta, f'{whose} beta = 4 beta_e C_tl / V_t', '1/s'),
        'gamma': _pos(_NOMINAL.gamma, f'{whose} gamma = 4 beta_e C_d w / (V_t sqrt(rho))',
                      'Pa^0.5/(m s)'),
        'kv': _pos(_NOMINAL.kv, f'{whose} valve spool gain kv (paper: 1.3333e-5 m/mA)', 'm/A'),
        'Ps': _pos(_NOMINAL.Ps, f'{whose} supply pressure Ps', 'Pa'),
        'd': _pos(_NOMINAL.d, f'{whose} load factor d in tau_L = mL sin(d x1)', 'rad/m'),
    }


_SHARED = {
    'rate_hz': _f(1000.0, 'control/sample rate', 'Hz', 1.0, 1.0e6, read_only=True),
    'joint_name': Spec(str, 'eha_joint', 'name of the joint in JointState messages',
                       read_only=True),
}

SCHEMA: dict[str, dict[str, Spec]] = {
    'eha_sim': {
        **_SHARED,
        **_model_specs('plant'),
        'mL': _nonneg(98.0, 'load amplitude mL (case 2: mean amplitude)', 'N'),
        'load_case': Spec(int, 1, '1: constant mL, 2: mL (1 + sin(2 pi f t))', '', 1, 2),
        'mL_mod_freq_hz': _nonneg(3.0, 'case-2 modulation frequency f', 'Hz'),
        'noise': Spec(bool, True, 'add Gaussian sensor noise'),
        'seed': Spec(int, 0, 'noise random seed', '', 0, 2**32 - 1),
        'position_range': _pos(0.1, 'position sensor range (sigma = frac * range)', 'm'),
        'pressure_range': _pos(1.0e7, 'pressure sensor range (sigma = frac * range)', 'Pa'),
        'position_noise_frac': _nonneg(0.00035, 'position noise sigma / range'),
        'pressure_noise_frac': _nonneg(0.0015, 'pressure noise sigma / range'),
        'velocity_noise_std': _nonneg(0.0, 'velocity noise sigma', 'm/s'),
        'max_step': _f(1.0e-4, 'largest plant integration step', 's', 0.0, 1.0e-3, lo_open=True),
        'i_max': _pos(0.05, 'valve current limit applied by the plant', 'A'),
        'command_delay': Spec(int, 4, 'the command deadline d in samples: the horizon '
                              'that answers a message whose newest sample is k starts at '
                              'sample k + d, so it has d sample periods to arrive (set the '
                              "controller's delay_comp to the same d)", '', 1, 20,
                              read_only=True),
        'samples_per_message': Spec(int, 5, 'samples M per joint_state_series message (and '
                                    'per observation message): the loop runs on every '
                                    'sample, the messages at rate_hz / M', '', 1, 50,
                                    read_only=True),
        'stroke': _pos(0.05, 'cylinder end stops at +-stroke: the piston stops there '
                       '(inelastic contact, counted)', 'm'),
    },
    'eha_controller': {
        **_SHARED,
        **_model_specs('controller model:'),
        'design': Spec(str, 'discrete', "'cascade': gains K1, K2, K3 (paper); 'poles': "
                       '(s + pole_real)(s^2 + 2 pole_zeta pole_wn s + pole_wn^2) in the continuous law; '
                       "'discrete': the same poles (z = e^{sT}) on the exact ZOH model", '',
                       choices=('cascade', 'poles', 'discrete')),
        'K1': _pos(200.0, 'position gain K1 (cascade design)', '1/s'),
        'K2': _pos(3000.0, 'velocity gain K2 (cascade design)', '1/s'),
        'K3': _pos(10000.0, 'pressure gain K3 (cascade design)', '1/s'),
        'pole_real': _pos(20.0, 'real closed-loop pole (poles and discrete designs)', 'rad/s'),
        'pole_wn': _pos(5740.0, 'natural frequency of the pole pair (poles design; discrete '
                        'with keep_mode false)', 'rad/s'),
        'pole_zeta': _pos(0.0002, 'damping of the pole pair (poles design; discrete with '
                          'keep_mode false)'),
        'keep_mode': Spec(bool, True, "discrete design: keep the hydraulic mode's open-loop "
                          'poles (pole_wn, pole_zeta unused); false: place them too'),
        'observer': Spec(bool, True, 'estimate mL with the load-torque observer eq. (18)'),
        'Ka': _pos(30000.0, 'observer gain Ka'),
        'mu': Spec(int, 1, 'observer exponent mu (positive odd integer)', '', 1, 15, odd=True),
        'mL_init': _nonneg(0.0, 'initial load amplitude estimate', 'N'),
        'sign_mode': Spec(str, 'previous', "sgn(u) in eq. (11): 'previous' sample (Remark 2) "
                          "or 'numerator' (exact: the sign of the bracket)", '',
                          choices=('previous', 'numerator')),
        'delay_comp': Spec(int, 4, 'samples of transport delay compensated by prediction',
                           '', 0, 20),
        'horizon': Spec(int, 16, 'currents per valve_command: the plan for this many samples '
                        'from the deadline on (packetized predictive control); at least '
                        'samples_per_message, more to ride through late or lost commands',
                        '', 1, 200, read_only=True),
        'lead_s': _nonneg(0.0, 'extra reference lead beyond the compensated delay', 's', 0.1),
        'i_max': _pos(0.05, 'controller current limit', 'A'),
        # --- valve-flow gain estimate (eha_control.core.flow_adapt, issue 7 part 3) ---
        'flow_adapt': Spec(bool, True, 'estimate the valve-flow gain theta (plant gamma kv '
                           "sqrt(Ps - sgn(u) x3) over the model's) on line from the filtered "
                           'pressure-equation regression; divide the current by it'),
        'flow_adapt_rate': _pos(1.0, 'flow_adapt: forgetting rate of the recursive least '
                                'squares while excited (memory ~ 1/rate)', '1/s', 1000.0),
        'flow_adapt_filter': _pos(20.0, 'flow_adapt: bandwidth lambda of the regression '
                                  'filter 1/(s + lambda)', 'rad/s', 10000.0),
        'flow_adapt_leak': _nonneg(0.1, 'flow_adapt: leakage of theta to 1 (and of the '
                                   'covariance) when not excited (standing still)', '1/s',
                                   1000.0),
        # --- no resonance band (issue 14: eha_control.core.flow_adapt, observer, laws) ---
        'flow_adapt_regression': Spec(str, 'position', "flow_adapt: 'position' integrates the "
                                      'pressure equation with the position increment, exact '
                                      'over the hold interval whatever the hydraulic mode does '
                                      "between samples (issue 14); 'velocity' with the "
                                      'trapezoid of the sampled velocity (issue 7), which misses '
                                      'up to half the flow when the mode is near the sample '
                                      'rate', '', choices=('velocity', 'position')),
        'observer_hold_correction': Spec(bool, True, 'feed the load observer the pressure '
                                         "sample less kappa x1d'' at the sample, the offset the "
                                         'ringing of the zero-order-hold steps puts into it '
                                         '(observer.hold_correction_gain; removes the 1 kHz '
                                         'load-estimate bias)'),
        'feedback_filter': _nonneg(600.0, 'discrete design: bandwidth of a first-order '
                                   'low-pass on the state feedback K (x - xd) (0: off); above '
                                   'it the feedback is blind to the hydraulic mode aliased by '
                                   "a plant whose stiffness is off the model's, which long "
                                   'predictions otherwise undamp', 'rad/s', 1.0e5),
        # --- baselines (eha_control.core.baselines, issue 7) ---
        'controller': Spec(str, 'flatness_observer', "position controller: 'flatness_observer' "
                           "(paper: cascade + load observer), 'flatness' (observer off), 'dob' "
                           "(cascade + Q-filter disturbance observer), 'pid' (PID + pressure "
                           'feedback, velocity/acceleration feed-forward)', '',
                           choices=('flatness_observer', 'flatness', 'dob', 'pid')),
        'dob_bandwidth': _pos(300.0, 'dob: Q-filter bandwidth of the disturbance observer',
                              'rad/s'),
        'pid_bandwidth': _pos(100.0, 'pid: double real closed-loop pole of the position loop',
                              'rad/s'),
        'pid_zeta': _pos(0.7, 'pid: damping placed on the hydraulic mode (pressure feedback)'),
    },
    'eha_reference': {
        **_SHARED,
        'profile': Spec(str, 'sine', 'reference profile', '', choices=('sine', 'step',
                                                                        'constant')),
        'amplitude': _f(0.015, 'sine: amplitude a in a (1 - e^{-c t}) sin(2 pi f t)', 'm',
                        -0.05, 0.05),
        'frequency_hz': _nonneg(1.0, 'sine: frequency f', 'Hz', 50.0),
        'rise_rate': _nonneg(10.0, 'sine: envelope rate c', '1/s'),
        'step_height': _f(0.01, 'step: height', 'm', -0.05, 0.05),
        'step_time': _nonneg(0.2, 'step: start time', 's'),
        'step_duration': _pos(0.3, 'step: transition duration (septic, C^3)', 's'),
        'position': _f(0.0, 'constant: position; step: start position', 'm', -0.05, 0.05),
        'preview': Spec(int, 64, 'reference points per message (1 per sample, from the stamp)',
                        '', 1, 1000),
    },
}


def node_local_spec(node: str, name: str) -> Spec | None:
    """The ``Spec`` of a node-local parameter (``eha_control.params.node_local``), or None."""
    e = NODE_LOCAL.get(node, {}).get(name)
    if e is None:
        return None
    return Spec(type(e.default), e.default, e.description, '',
                -INF if e.lo is None else e.lo, INF if e.hi is None else e.hi,
                read_only=e.read_only)


def closest(name: Any, names: Any, cutoff: float = 0.6) -> str | None:
    """The entry of ``names`` closest to ``name`` (difflib), or None if none is close.

    Node names share their ``eha_`` prefix: compare them with ``cutoff=NODE_CUTOFF``, so
    that ``controller_manager`` is not taken for a typo of ``eha_controller``."""
    hits = difflib.get_close_matches(str(name), [str(n) for n in names], n=1, cutoff=cutoff)
    return hits[0] if hits else None


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to one short line (an error message is one line)."""
    text = repr(value)
    return text if len(text) <= limit and '\n' not in text else text[:limit - 3] + '...'


def check(node: str, name: str, value: Any, source: str = '<value>', *,
          node_local: bool = False) -> Any:
    """Return ``value`` if valid for ``node.name``, else raise ``ParamError`` saying why.

    ``node_local``: also accept the node's own parameters (``eha_control.params.node_local``).
    ``node`` may be ``eha_driver``: its section is checked against ``eha_sim``'s schema."""
    specs = SCHEMA.get(SECTION_OF.get(node, node))
    if specs is None and node in NODE_LOCAL:  # eha_recorder: node-local parameters only
        specs = {}
    if specs is None:
        near = closest(node, NODES, NODE_CUTOFF)
        msg = (f'{source}: unknown node section {node!r}; expected one of {", ".join(NODES)}'
               + (f' (did you mean {near}?)' if near else ''))
        raise ParamError(msg)
    spec = specs.get(name)
    if spec is None and node_local:
        spec = node_local_spec(node, name)
    if spec is None:
        local = node_local_spec(node, name) is not None
        known = set(specs)
        if node_local:
            known |= set(NODE_LOCAL.get(node, {}))
        near = None if local else closest(name, known)
        msg = (f'{source}: unknown parameter {node}.{name}'
               + (f' (did you mean {near}?)' if near else '')
               + f'; known for {node}: {", ".join(sorted(known))}' + (
                   f' ({name} is a parameter of the {node} node only: `eha run --set` '
                   'and the params file reach it)' if local else ''))
        raise ParamError(msg)
    where = f'{source}: {node}.{name} = {_short(value)}'
    if spec.type is float:
        if isinstance(value, bool) or not isinstance(value, float):
            hint = f' (write {value}.0)' if isinstance(value, int) and not isinstance(
                value, bool) and abs(value) < 10**15 else ''
            msg = f'{where} has the wrong type: expected {spec.range_text()}{hint}'
            raise ParamError(msg)
    elif spec.type is int:
        if isinstance(value, bool) or not isinstance(value, int):
            msg = f'{where} has the wrong type: expected {spec.range_text()}'
            raise ParamError(msg)
    elif not isinstance(value, spec.type):
        msg = f'{where} has the wrong type: expected {spec.range_text()}'
        raise ParamError(msg)
    if spec.type is list and not all(isinstance(x, str) for x in value):
        msg = f'{where} has the wrong type: expected {spec.range_text()}'
        raise ParamError(msg)
    if spec.choices and value not in spec.choices:
        msg = f'{where} is not allowed: expected {spec.range_text()}'
        raise ParamError(msg)
    if spec.type is str and not value and spec.default != '':
        msg = f'{where} is not allowed: expected {spec.range_text()}'
        raise ParamError(msg)
    if spec.type in (int, float):
        bad = ((spec.type is float and not math.isfinite(value)) or value > spec.hi
               or value < spec.lo or (spec.lo_open and value <= spec.lo))
        if spec.odd and value % 2 != 1:
            bad = True
        if bad:
            msg = f'{where} is out of range: expected {spec.range_text()}'
            raise ParamError(msg)
    return value


def defaults() -> dict[str, dict[str, Any]]:
    return {node: {n: s.default for n, s in specs.items()} for node, specs in SCHEMA.items()}


