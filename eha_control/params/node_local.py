"""The node-local parameters of every node: the run-time plumbing outside the shared schema.

``eha_control.params.SCHEMA`` holds what the model, the law and the reference need (and
``eha sim`` reads); the nodes also declare these (durations, files, safety limits, the
device address, scheduling).  They live here, pure (no rclpy), so that one params file is
checked the same way by the nodes and by the commands that read it (``eha run``,
``eha sim``, ``eha check``): ``params.load_params`` accepts them in their node's section,
and ``eha run --set NODE.NAME=VALUE`` reaches them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


__all__ = ['CONTROLLER_EXTRAS', 'DRIVER_EXTRAS', 'Extra', 'NODE_LOCAL', 'PLANT_EXTRAS',
           'REALTIME_PRIORITY', 'REFERENCE_EXTRAS', 'SAFETY_EXTRAS', 'SIM_RUN_EXTRAS']


@dataclass(frozen=True)
class Extra:
    """A node-local parameter that is not part of the shared schema (run-time plumbing)."""

    name: str
    default: Any
    description: str
    lo: float | None = None
    hi: float | None = None
    read_only: bool = True


#: node-local on the loop's nodes (plant and controller): SCHED_FIFO for the whole process
REALTIME_PRIORITY = Extra(
    'realtime_priority', 0, 'realtime mode: run every thread of this process (executor and '
    'DDS) under SCHED_FIFO at this priority (1-98, as ros2_control_node\'s thread_priority); '
    '0: normal scheduling.  Needs CAP_SYS_NICE or an rtprio limit; if refused the node warns '
    'and runs on.  Ignored in lockstep', 0, 98)

#: the run's length and reporting (set by ``eha run`` itself)
SIM_RUN_EXTRAS = (
    Extra('duration', 0.0, 'run length [s]; the sim stops after round(duration*rate)+1 samples '
          '(0: run until shut down)', 0.0, 1.0e9),
    Extra('summary_file', '', 'write the run summary (rate, lost commands, RTT) as JSON here '
          "at the end of the run and at exit ('': do not write)"),
    Extra('wait_for_subscribers', 0, 'wait for this many sim/ground_truth subscriptions '
          '(monitor, recorder) before publishing sample 0', 0, 100),
    Extra('joint_states_rate', 50.0, 'publish the newest sample on joint_states (for RViz, '
          'robot_state_publisher, PlotJuggler) at this rate [Hz], rounded to whole messages '
          'of samples (0: never)', 0.0, 1000.0),
)
#: node parameters of the safety layer: (name, default, description, lo, hi); the plant
#: nodes declare them (``eha_sim.ros.sim_node.EXTRAS``), the README ("Bring up your own actuator") explains them
SAFETY_PARAMS: tuple[tuple[str, float, str, float, float], ...] = (
    ('command_timeout', 0.01, 'command watchdog [s]: a horizon received longer ago than '
     'this (the device clock) covers no sample; a sample no horizon covers gets '
     'safe_current, latched until a command answers a sample at or after the trip',
     1.0e-4, 10.0),
    ('safe_current', 0.0, 'current of a sample the watchdog holds [A] (|.| <= i_max)',
     -1.0, 1.0),
    ('position_min', -0.045, 'position soft limit [m]: at or below it a current driving '
     'further out (u < 0) is refused', -10.0, 10.0),
    ('position_max', 0.045, 'position soft limit [m]: at or above it a current driving '
     'further out (u > 0) is refused', -10.0, 10.0),
    ('velocity_limit', 0.5, 'velocity limit [m/s]: beyond it a current in the direction of '
     'motion is refused', 1.0e-6, 100.0),
    ('max_command_age', 0.02, 'a valve_command answering a sample more than this before '
     'the newest published one is rejected as stale [s] (judged by sample index, not by '
     'another host\'s clock)', 1.0e-4, 10.0),
    ('session_timeout', 0.0, 'one commander at a time: a valve_command of another controller '
     'session (header.frame_id) than the one holding the plant is refused until the holder '
     'has been silent this long (this host\'s receipt clock) [s]; 0.0: command_timeout',
     0.0, 60.0),
    ('fault_holdoff', 0.5, 'after a driver fault the current stays 0 until no fault was '
     'reported for this long [s]', 0.0, 60.0),
)

#: the safety layer's parameters (every plant node: sim and drivers; eha_sim.safety)
SAFETY_EXTRAS = tuple(Extra(n, d, desc, lo, hi) for n, d, desc, lo, hi in SAFETY_PARAMS)
#: every plant node (``eha_sim.ros.sim_node.PlantNode``: the sim and the drivers)
PLANT_EXTRAS = SIM_RUN_EXTRAS + SAFETY_EXTRAS + (REALTIME_PRIORITY,)

DRIVER_EXTRAS = (
    Extra('device_host', '127.0.0.1', 'actuator address (UDP, wire format eha_sim.device.wire)'),
    Extra('device_port', 47800, 'actuator UDP port', 1, 65535),
    Extra('sensor_timeout', 0.02, 'no valid sensor frame for this long -> driver fault [s]',
          1.0e-3, 10.0),
    Extra('connect_timeout', 0.5, 'one start-up attempt to reach the device waits this long; '
          'the node keeps retrying [s]', 0.01, 60.0),
)

CONTROLLER_EXTRAS = (
    Extra('state_timeout', 0.02, 'realtime: no valid joint_state_series message received for '
          'this long (this host\'s clock) is a lost state (reported) [s]', 1.0e-3, 10.0),
    Extra('clock_tolerance', 1.0, 'realtime: a joint_state_series or reference stamp further '
          'than this from this node\'s clock is refused (hosts whose clocks disagree by more '
          'are misconfigured); nothing else compares another host\'s stamps with this clock '
          '[s]', 1.0e-3, 1.0e6),
    Extra('wait_for_subscribers', 0, 'answer no joint_state_series message until this many '
          'controller_state subscriptions (monitor, recorder) have matched, so they record '
          'the run from its first command (the sim waits likewise for sim/ground_truth)',
          0, 100),
    REALTIME_PRIORITY,
)

REFERENCE_EXTRAS = (
    Extra('publish_every', 0, 'publish a preview every N samples (0: auto = preview // 2; 1: '
          'every sample); every sample stays covered while N <= preview, and the controller '
          'needs delay_comp + lead_s * rate <= preview - N', 0, 1000),
    Extra('clock_tolerance', 1.0, 'realtime: the first joint_state_series sample (the '
          'profile\'s t = 0) is refused when its stamp is further than this from this '
          'node\'s clock [s]; after it the previews follow the plant\'s stamps against this '
          'host\'s receipt times, whatever the clocks say', 1.0e-3, 1.0e6),
)

#: node name -> its node-local parameters by name
NODE_LOCAL: dict[str, dict[str, Extra]] = {
    'eha_sim': {e.name: e for e in PLANT_EXTRAS},
    'eha_controller': {e.name: e for e in CONTROLLER_EXTRAS},
    'eha_reference': {e.name: e for e in REFERENCE_EXTRAS},
    # the driver is a plant node: eha_sim's schema, the plant's and its own node-local ones
    'eha_driver': {e.name: e for e in PLANT_EXTRAS + DRIVER_EXTRAS},
}
