"""``eha_composed``: the sim, controller and reference nodes in one process, one executor.

The same three nodes as ``eha_sim_node``, ``eha_controller_node`` and ``eha_reference_node``
(same names, same parameters, same params file, same topics on DDS: a recorder, a monitor or
``ros2 topic echo`` see no difference), built in one rclpy context and spun by one
``EventsExecutor`` — what a C++ user gets from a component container.

Why: between endpoints of one process Fast DDS delivers intra-process, so ``joint_states``
reaches the controller's callback, and ``valve_command`` the sim's, through the executor's
event queue in the same thread, without the two thread wake-ups per message (DDS receive
thread, then executor thread) that dominate a cross-process hop on a small machine.  The
loop then costs CPU instead of scheduling latency (``eha bench``: ``lockstep_one_process``,
``realtime_one_process``).

What it gives up: the nodes share one interpreter, so one GIL and one failure domain (a
crashed controller takes the plant simulation with it, where in three processes the sim's
watchdog would take over).  Against hardware keep the plant driver in its own process; this
is for simulation, tuning and CI.

    eha_composed --ros-args --params-file config/eha.yaml [-p eha_sim:duration:=10.0 ...]
    ros2 run eha_joint eha_composed --ros-args --params-file ...    (colcon, full Jazzy)
    eha run --one-process ...                                     (bring-up, monitor, bag)

Node-specific values on the command line take the node name: ``-p eha_sim:seed:=3``.
"""

from __future__ import annotations

import sys
from typing import Any

from eha_control.ros.runtime import run_nodes

__all__ = ['COMPOSED_NODES', 'main']

#: the nodes this process holds, in build order (the plant last, so that its first sample
#: goes out when the controller and the reference already exist)
COMPOSED_NODES = ('eha_reference', 'eha_controller', 'eha_sim')


def _reference(args: Any) -> Any:
    from eha_control.ros.reference_node import ReferenceNode

    return ReferenceNode(args=args)


def _controller(args: Any) -> Any:
    from eha_control.ros.controller_node import ControllerNode

    return ControllerNode(args=args)


def _sim(args: Any) -> Any:
    from eha_sim.ros.sim_node import SimNode

    return SimNode(args=args)


def main(args: list[str] | None = None) -> int:
    return run_nodes([_reference, _controller, _sim], args, 'eha_composed')


if __name__ == '__main__':
    sys.exit(main())
