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


__all__ = ['AUTOSTART', 'CONTROLLER_EXTRAS', 'DEVICE_SAFETY', 'DRIVER_EXTRAS', 'Extra', 'NODE_LOCAL',
           'OBSERVATION_SAMPLES', 'PLANT_EXTRAS', 'REALTIME_PRIORITY', 'RECORDER_EXTRAS',
           'RECORDER_PRIORITY_BELOW',
           'REFERENCE_EXTRAS', 'SAFETY_EXTRAS', 'SIM_RUN_EXTRAS', 'WAIT_FOR_READERS',
           'recorder_priority']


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

#: node-local on the loop's nodes (plant, controller, reference): eha run's start-up handshake
WAIT_FOR_READERS = Extra(
    'wait_for_readers', -1, 'start-up handshake (eha run sets it): the recorders (readers of '
    'every topic) that each topic of this node must have matched, writer side, with the '
    "loop's own readers, before the node's first message: the plant waits for the "
    "controller's and (realtime) the reference's joint_state_series readers, the "
    "controller for the plant's valve_command reader, the reference for the controller's "
    'reference reader; the controller and the reference subscribe to their input only then, '
    'and once their participant knows its writer (a reader created before drops its first '
    'messages until discovery catches up), so the plant starts once the whole loop and its '
    'observers can hear it, with no settling '
    "time.  -1: off (the plant waits for one joint_state_series reader and the controller's "
    'valve_command writer, then 0.3 s)', -1, 100)

#: node-local on the plant and the controller: how many samples an observation message holds
OBSERVATION_SAMPLES = Extra(
    'observation_samples', 20, 'realtime: samples per message of the observation topics this '
    'node writes (the plant: applied_current, sim/ground_truth; the controller: '
    'controller_state), rounded up to whole loop messages (samples_per_message); every sample '
    'still reaches them, in fewer, larger messages: each message a node writes costs it and '
    'every reader CPU, and these topics are off the loop\'s path.  A partial message goes out '
    'when the run ends or its series pause.  0: one per loop message (as lockstep always '
    'does)', 0, 1000)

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
    WAIT_FOR_READERS,
    OBSERVATION_SAMPLES,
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
#: those a device applies itself (its watchdog and per-sample limits): the UDP device
#: emulator takes them from the same section, and ``eha run --plant emulator`` passes it
#: the values it gives the driver node
DEVICE_SAFETY = ('command_timeout', 'safe_current', 'position_min', 'position_max',
                 'velocity_limit')
#: every plant node is a lifecycle node (``rclpy.lifecycle``): who drives its transitions
AUTOSTART = Extra(
    'autostart', True, 'lifecycle: true = the node configures (opens the device) and '
    'activates (enables the valve) itself, as soon as it can; false = it waits in '
    "'unconfigured' for a manager (eha run, or ros2 lifecycle set /eha_sim configure, then "
    'activate).  No current leaves the plant before activate; deactivate drives it to 0 A and '
    'latches it there')
#: every plant node (``eha_sim.ros.sim_node.PlantNode``: the sim and the drivers)
PLANT_EXTRAS = SIM_RUN_EXTRAS + SAFETY_EXTRAS + (REALTIME_PRIORITY, AUTOSTART)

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
    WAIT_FOR_READERS,
    OBSERVATION_SAMPLES,
    REALTIME_PRIORITY,
)

REFERENCE_EXTRAS = (
    Extra('publish_every', 0, 'publish a preview every N samples (0: auto = preview // 2; 1: '
          'every sample); every sample stays covered while N <= preview, and the controller '
          'needs delay_comp + lead_s * rate <= preview - N', 0, 1000),
    WAIT_FOR_READERS,
    Extra('clock_tolerance', 1.0, 'realtime: the first joint_state_series sample (the '
          'profile\'s t = 0) is refused when its stamp is further than this from this '
          'node\'s clock [s]; after it the previews follow the plant\'s stamps against this '
          'host\'s receipt times, whatever the clocks say', 1.0e-3, 1.0e6),
)

#: how far below the loop's SCHED_FIFO priority ``eha run`` puts the recorder's
RECORDER_PRIORITY_BELOW = 10


def recorder_priority(loop_priority: int) -> int:
    """The recorder's SCHED_FIFO priority when the loop's nodes run at ``loop_priority``
    (0: none).  Below the loop, so it never delays a sample; above every normal process
    (the monitor, a build, ``stress-ng``), so the nodes' real-time threads are the only ones
    that can hold it back.  A recorder under SCHED_OTHER beside SCHED_FIFO nodes that use
    most of the machine lags by seconds and loses samples (issue 12: 2962 of 4815 lost)."""
    return max(1, loop_priority - RECORDER_PRIORITY_BELOW) if loop_priority > 0 else 0


#: every parameter of ``eha_recorder`` (all node-local: it has no section of the schema)
RECORDER_EXTRAS = (
    Extra('output_dir', '', "bag folder to create (must not exist); '' = bags/eha_<UTC time>"),
    Extra('chunk_bytes', 65536, 'MCAP chunk size limit [bytes]; bounds what SIGKILL can lose',
          1024, 16 * 1024 * 1024),
    Extra('flush_period_s', 0.2, 'a received message reaches the file within this time [s]',
          0.01, 10.0),
    Extra('queue_depth', 0, 'reader history per topic: 0 keeps all (a recorder that falls '
          'behind holds every sample DDS delivered until it writes it); N > 0 keeps the newest '
          'N messages (older ones unwritten are dropped, and counted)', 0, 100000),
    Extra('topics', [''], 'contract topic names to record; empty = all'),
    Extra('params_file', '', "the run's params YAML, stored in the bag's custom_data; its "
          'eha_sim.rate_hz is the sample period the recorder checks the series against'),
    Extra('overrides', '', "the run's NODE.PARAM=VALUE overrides on top of params_file, "
          "separated by ';' (eha run --set/--case/--seed/--delay), stored in the bag's "
          'custom_data'),
    Extra('match_timeout_s', 10.0, 'subscribe to sim/ground_truth after this long even if a '
          'loop topic has no publisher yet [s]', 0.0, 600.0),
    Extra('defer_ground_truth', True, 'subscribe to sim/ground_truth only once the loop topics '
          'have publishers (see the recorder module doc, start-up); false: at once, for a '
          "bring-up whose writers wait for this recorder's readers (eha run: wait_for_readers)"),
    Extra('expect_samples', 0, 'on stop, keep draining (up to 4 s) until every series topic '
          'holds this many distinct samples; 0 = unknown (drain until 0.2 s quiet)',
          0, 2**31 - 1),
    Extra('stop_after_s', 0.0, 'stop and close after this long; 0 = until SIGINT/SIGTERM [s]',
          0.0, 1.0e6),
    Extra('lag_warn_s', 0.05, 'realtime: warn when a message arrives more than this after '
          'the stamp of its newest sample [s]', 1.0e-3, 60.0),
    Extra('realtime_priority', 0, 'run every thread of the recorder (executor and DDS) under '
          'SCHED_FIFO at this priority (1-98); eha run sets it 10 below the loop nodes\' when '
          'they take one (eha_control.params.node_local.recorder_priority); 0: normal '
          'scheduling.  Refused (no CAP_SYS_NICE or rtprio limit): the recorder warns and '
          'runs on', 0, 98),
)

#: node name -> its node-local parameters by name
NODE_LOCAL: dict[str, dict[str, Extra]] = {
    'eha_sim': {e.name: e for e in PLANT_EXTRAS},
    'eha_controller': {e.name: e for e in CONTROLLER_EXTRAS},
    'eha_reference': {e.name: e for e in REFERENCE_EXTRAS},
    # the driver is a plant node: eha_sim's schema, the plant's and its own node-local ones
    'eha_driver': {e.name: e for e in PLANT_EXTRAS + DRIVER_EXTRAS},
    'eha_recorder': {e.name: e for e in RECORDER_EXTRAS},
}
