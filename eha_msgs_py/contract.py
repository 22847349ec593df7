"""The eha_joint topic contract: every topic name, message type, field meaning, unit and QoS.

This module is the only place that knows them.  The sim node, the controller, the reference,
the recorder, the report and any hardware driver import it; the README's "ROS API" table is
generated from ``TOPICS`` (``python -m eha_msgs_py.contract`` prints it).

Standard messages from common_interfaces only, SI units (REP 103), relative names (REP 135:
push the nodes into a namespace or remap from outside).  Stamps are the *sample* time the
values apply to, in the node clock (ROS time; simulated time on /clock in lockstep mode).

Imports message modules (``sensor_msgs`` etc.), not rclpy itself, except for QoS objects,
which are built lazily by ``qos()``.
"""

from __future__ import annotations

import math

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from eha_msgs_py.errors import ContractError, joint_index, require_finite
from eha_msgs_py.units import force_from_pressure, pressure_from_force

__all__ = [
    'APPLIED_CURRENT',
    'APPLIED_SIGNALS',
    'CLOCK',
    'CONTROLLER_SIGNALS',
    'CONTROLLER_STATE',
    'ContractError',
    'DIAGNOSTICS',
    'ESTOP',
    'ESTOP_RESET',
    'GROUND_TRUTH',
    'GROUND_TRUTH_SIGNALS',
    'JOINT_STATES',
    'JOINT_STATE_SERIES',
    'REFERENCE',
    'SERIES_TOPICS',
    'SERVICES',
    'SOURCE_CODES',
    'Service',
    'TOPICS',
    'Topic',
    'VALVE_COMMAND',
    'check_stamp',
    'force_from_pressure',
    'make_horizon',
    'make_reference',
    'make_state',
    'make_state_series',
    'ns_to_time',
    'pressure_from_force',
    'read_reference',
    'read_state',
    'time_to_ns',
]


@dataclass(frozen=True)
class Topic:
    name: str  #: relative topic name (absolute only for ROS-wide topics)
    type: type
    publisher: str
    fields: str  #: field meanings and units
    reliable: bool = True
    depth: int = 10
    transient_local: bool = False

    @property
    def type_name(self) -> str:
        mod = self.type.__module__.split('.')[0]
        return f'{mod}/msg/{self.type.__name__}'

    def qos(self, depth: int | None = None) -> Any:
        """The rclpy ``QoSProfile`` for this topic (subscribers; publishers take
        ``writer_qos``, the same but for the history depth)."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.depth if depth is None else depth,
            reliability=ReliabilityPolicy.RELIABLE if self.reliable
            else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if self.transient_local
            else DurabilityPolicy.VOLATILE,
        )

    def writer_qos(self, message_rate_hz: float | None = None) -> Any:
        """``qos()`` with a writer history of ``WRITER_HISTORY_S`` of messages at
        ``message_rate_hz`` (at least ``WRITER_DEPTH`` messages; None: ``WRITER_DEPTH``).

        A reliable writer repairs a reader that fell behind only from its own history:
        with the control topics' depth of 10, a recorder that stalls 3 ms in a 3.5 k
        samples/s lockstep run loses samples.  History depth is not part of QoS matching,
        and each reader still keeps only its own depth (the controller the newest 10
        states), so the deep writer history costs the loop nothing."""
        if not self.reliable:
            return self.qos(self.depth)
        return self.qos(writer_depth(message_rate_hz, self.depth))

    @property
    def qos_text(self) -> str:
        rel = 'reliable' if self.reliable else 'best effort'
        dur = 'transient local' if self.transient_local else 'volatile'
        return f'{rel}, keep last {self.depth}, {dur}'


#: Named signals of ``controller_state`` (one point per measured sample, values in
#: ``points[i].positions``), with units.
CONTROLLER_SIGNALS: tuple[tuple[str, str], ...] = (
    ('e1', 'm'),  # y1 - x1d at the sample (measured position)
    ('x1d', 'm'),  # reference position at the sample
    ('mL_hat', 'N'),  # observer estimate of the load amplitude, after the sample
    ('tau_L_hat', 'N'),  # estimated load force mL_hat sin(d y1)
    ('x3_star', 'Pa'),  # the law's desired load pressure planned for the sample
    ('u', 'A'),  # the current planned for the sample (the newest horizon's element for it)
)

#: Named signals of ``sim/ground_truth``, with units.
GROUND_TRUTH_SIGNALS: tuple[tuple[str, str], ...] = (
    ('x1', 'm'),
    ('x2', 'm/s'),
    ('x3', 'Pa'),
    ('mL', 'N'),
    ('tau_L', 'N'),
)

#: Named signals of ``applied_current``: the current the device applied over
#: [t_k, t_{k+1}) and where it came from (``SOURCE_CODES``).
APPLIED_SIGNALS: tuple[tuple[str, str], ...] = (
    ('current', 'A'),
    ('source', 'code'),
)
#: ``applied_current``'s ``source``: the newest horizon due for the sample (fresh), an older
#: one (buffered), none (uncovered: the watchdog's 0 A), before the first command (idle),
#: the plant's safe state (e-stop, driver fault, disabled: 0 A).
SOURCE_CODES: tuple[str, ...] = ('fresh', 'buffered', 'uncovered', 'idle', 'safe')

#: History depth of the observation-only topics: deep, so a monitor or recorder that falls
#: behind for a moment catches up through reliable re-sends instead of losing samples.  The
#: control topics stay shallow: a stale state or command is worse than none.
OBSERVATION_DEPTH = 1000
#: Writer history of every reliable topic (``Topic.writer_qos``): at least this many
#: messages, and at least ``WRITER_HISTORY_S`` of them (a recorder that stalls that long
#: still gets every sample; 1000 messages were 1 s at one sample per message)
WRITER_DEPTH = 1000
WRITER_HISTORY_S = 5.0


def writer_depth(message_rate_hz: float | None, depth: int = 0) -> int:
    """The writer history [messages] for a topic published at ``message_rate_hz``."""
    n = WRITER_DEPTH if message_rate_hz is None else math.ceil(WRITER_HISTORY_S
                                                               * message_rate_hz)
    return max(depth, WRITER_DEPTH, n)

_SERIES = ('points[i] at header.stamp + time_from_start (= i/rate): the samples of one '
           'message, samples_per_message of them (the run\'s last message may hold fewer)')

JOINT_STATE_SERIES = Topic(
    'joint_state_series', JointTrajectory, 'plant (sim or driver)',
    'joint_names=[joint]; ' + _SERIES + ': positions=[x1 m], velocities=[x2 m/s], '
    'effort=[A*x3 N, hydraulic force]; header.stamp = time of points[0]',
)
VALVE_COMMAND = Topic(
    'valve_command', JointTrajectory, 'controller',
    'the horizon: joint_names=[joint]; points[i].effort=[u A] for the sample at header.stamp '
    '+ time_from_start; header.stamp = the newest joint_state_series sample it answers; '
    'header.frame_id = the controller session',
)
APPLIED_CURRENT = Topic(
    'applied_current', JointTrajectory, 'plant (sim or driver)',
    'joint_names=[' + ', '.join(n for n, _ in APPLIED_SIGNALS) + ']; ' + _SERIES
    + ': positions=[current applied over the sample, after limits and watchdog, A; source: '
    + ', '.join(f'{i} {n}' for i, n in enumerate(SOURCE_CODES)) + ']',
    depth=OBSERVATION_DEPTH,
)
JOINT_STATES = Topic(
    'joint_states', JointState, 'plant (sim or driver)',
    'for standard tools (RViz, robot_state_publisher, PlotJuggler), the newest sample at '
    'joint_states_rate: name=[joint]; position=[x1 m]; velocity=[x2 m/s]; effort=[A*x3 N]; '
    'stamp = sample time',
)
REFERENCE = Topic(
    'reference', JointTrajectory, 'reference',
    'joint_names=[joint]; points[i]: positions=[x1d m], velocities=[x1d\' m/s], '
    'accelerations=[x1d\'\' m/s^2], effort=[x1d\'\'\' m/s^3, jerk], time_from_start = '
    'i/rate; header.stamp = time of points[0]; preview of `preview` samples',
)
CONTROLLER_STATE = Topic(
    'controller_state', JointTrajectory, 'controller',
    'joint_names=[' + ', '.join(n for n, _ in CONTROLLER_SIGNALS) + ']; ' + _SERIES
    + ': positions[i] = value in ' + ', '.join(u for _, u in CONTROLLER_SIGNALS),
    depth=OBSERVATION_DEPTH,
)
GROUND_TRUTH = Topic(
    'sim/ground_truth', JointTrajectory, 'sim only',
    'joint_names=[' + ', '.join(n for n, _ in GROUND_TRUTH_SIGNALS) + ']; ' + _SERIES
    + ': positions = noise-free values in ' + ', '.join(u for _, u in GROUND_TRUTH_SIGNALS),
    depth=OBSERVATION_DEPTH,
)
ESTOP = Topic(
    'estop', Bool, 'operator',
    'data=true latches the valve current to 0 (plant node, sim or driver); it stays 0 after '
    'data=false until the `estop_reset` service is called', depth=1, transient_local=True,
)
DIAGNOSTICS = Topic(
    '/diagnostics', DiagnosticArray, 'every node',
    'diagnostic_msgs status per node: loop rate, samples, commands, latency, faults',
)
CLOCK = Topic(
    '/clock', Clock, 'sim (lockstep mode only)', 'simulated time, one tick per message',
    depth=1,
)
#: the topics that carry the samples of the run (a recorder that keeps them keeps the run)
SERIES_TOPICS = ('joint_state_series', 'applied_current', 'controller_state', 'sim/ground_truth')


@dataclass(frozen=True)
class Service:
    name: str  #: relative service name
    type: type
    server: str
    meaning: str

    @property
    def type_name(self) -> str:
        mod = self.type.__module__.split('.')[0]
        return f'{mod}/srv/{self.type.__name__}'


ESTOP_RESET = Service(
    'estop_reset', Trigger, 'plant (sim or driver)',
    'clears a latched e-stop; refused (success=false) while `estop` is still true',
)
SERVICES: tuple[Service, ...] = (ESTOP_RESET,)

TOPICS: tuple[Topic, ...] = (
    JOINT_STATE_SERIES, VALVE_COMMAND, APPLIED_CURRENT, JOINT_STATES, REFERENCE,
    CONTROLLER_STATE, GROUND_TRUTH, ESTOP, DIAGNOSTICS, CLOCK,
)


def ns_to_time(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def check_stamp(stamp_ns: int, now_ns: int, what: str, *, max_age_ns: int,
                future_ns: int) -> int:
    """``stamp_ns`` if it is neither more than ``future_ns`` ahead of ``now_ns`` nor more than
    ``max_age_ns`` behind it, else ``ContractError`` (a stamp from the future or far past)."""
    if stamp_ns > now_ns + future_ns:
        msg = (f'{what}: stamp {stamp_ns * 1e-9:.6f} s is {(stamp_ns - now_ns) * 1e-6:.3f} ms '
               'in the future')
        raise ContractError(msg)
    if stamp_ns < now_ns - max_age_ns:
        msg = f'{what}: stamp {stamp_ns * 1e-9:.6f} s is {(now_ns - stamp_ns) * 1e-6:.3f} ms old'
        raise ContractError(msg)
    return stamp_ns


def make_state(stamp_ns: int, joint: str, x1: float, x2: float, force: float,
               msg: JointState | None = None) -> JointState:
    """``joint_states`` message; ``force = force_from_pressure(A, x3)``."""
    msg = msg if msg is not None else JointState()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.name = [joint]
    msg.position = [x1]
    msg.velocity = [x2]
    msg.effort = [force]
    return msg


def read_state(msg: JointState, joint: str) -> tuple[int, float, float, float]:
    """(stamp_ns, x1 m, x2 m/s, force N) of ``joint``, or ``ContractError``."""
    i = joint_index(msg.name, joint, JOINT_STATES.name)
    n = len(msg.name)
    if len(msg.position) != n or len(msg.velocity) != n or len(msg.effort) != n:
        e = (f'{JOINT_STATES.name}: {n} names but {len(msg.position)} positions, '
             f'{len(msg.velocity)} velocities, {len(msg.effort)} efforts')
        raise ContractError(e)
    vals = (msg.position[i], msg.velocity[i], msg.effort[i])
    require_finite(vals, JOINT_STATES.name)
    return (time_to_ns(msg.header.stamp), *vals)


def _point(positions: Sequence[float] = (), velocities: Sequence[float] = (),
           effort: Sequence[float] = (), off_ns: int = 0) -> JointTrajectoryPoint:
    pt = JointTrajectoryPoint()
    pt.positions, pt.velocities, pt.effort = list(positions), list(velocities), list(effort)
    pt.time_from_start = Duration(sec=off_ns // 1_000_000_000, nanosec=off_ns % 1_000_000_000)
    return pt


def make_state_series(stamp_ns: int, dt_ns: int, joint: str,
                      samples: Sequence[tuple[float, float, float]]) -> JointTrajectory:
    """``joint_state_series`` message: samples[i] = (x1, x2, force) at stamp + i dt."""
    msg = JointTrajectory()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.joint_names = [joint]
    msg.points = [_point([x1], [x2], [f], i * dt_ns) for i, (x1, x2, f) in enumerate(samples)]
    return msg


def make_horizon(answered_ns: int, joint: str, currents: Sequence[tuple[int, float]],
                 session: str = '') -> JointTrajectory:
    """``valve_command`` message: currents[i] = (offset from ``answered_ns`` [ns], u [A])."""
    msg = JointTrajectory()
    msg.header.stamp = ns_to_time(answered_ns)
    msg.header.frame_id = session
    msg.joint_names = [joint]
    msg.points = [_point(effort=[u], off_ns=off) for off, u in currents]
    return msg


def make_reference(stamp_ns: int, dt_ns: int, joint: str,
                   samples: list[tuple[float, float, float, float]]) -> JointTrajectory:
    """``reference`` message: samples[i] = (x1d, x1d', x1d'', x1d''') at stamp + i dt."""
    msg = JointTrajectory()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.joint_names = [joint]
    points = []
    for i, (r0, r1, r2, r3) in enumerate(samples):
        pt = JointTrajectoryPoint()
        pt.positions = [r0]
        pt.velocities = [r1]
        pt.accelerations = [r2]
        pt.effort = [r3]
        off = i * dt_ns
        pt.time_from_start = Duration(sec=off // 1_000_000_000, nanosec=off % 1_000_000_000)
        points.append(pt)
    msg.points = points
    return msg


def read_reference(msg: JointTrajectory,
                   joint: str) -> list[tuple[int, tuple[float, float, float, float]]]:
    """[(time_ns, (x1d, x1d', x1d'', x1d'''))] of ``joint``, or ``ContractError``."""
    j = joint_index(msg.joint_names, joint, REFERENCE.name)
    n = len(msg.joint_names)
    base = time_to_ns(msg.header.stamp)
    out = []
    for pt in msg.points:
        if not (len(pt.positions) == len(pt.velocities) == len(pt.accelerations)
                == len(pt.effort) == n):
            e = f'{REFERENCE.name}: a point does not carry {n} position/velocity/accel/jerk'
            raise ContractError(e)
        vals = (pt.positions[j], pt.velocities[j], pt.accelerations[j], pt.effort[j])
        require_finite(vals, REFERENCE.name)
        off = pt.time_from_start.sec * 1_000_000_000 + pt.time_from_start.nanosec
        out.append((base + off, vals))
    return out


def markdown_table() -> str:
    rows = ['| topic | type | publisher | fields (SI units) | QoS |', '|---|---|---|---|---|']
    for t in TOPICS:
        rows.append(f'| `{t.name}` | `{t.type_name}` | {t.publisher} | {t.fields} | '
                    f'{t.qos_text} |')
    return '\n'.join(rows)


if __name__ == '__main__':  # pragma: no cover
    print(markdown_table())
