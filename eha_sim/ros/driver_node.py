"""``eha_driver`` node: a real actuator on UDP (``eha_sim.device.udp_driver.UdpDriver``, wire
format ``eha_sim.device.wire`` v2: commands as horizons) behind the same plant node as the sim
(``eha_sim.ros.sim_node.PlantNode``): the same contract topics, message validation, limits,
e-stop, fault handling and diagnostics.  Realtime only (``use_sim_time: false``).

The device runs the sample clock, applies the horizons and runs the watchdog
(``command_timeout``: the device must be configured with the node's value; the emulator
takes it from the same params file or ``--set``).  The node adopts the device's sample
numbering and clock (``UdpDriver.start``): its sample n is the device's sample ``k0 + n``,
it wakes as each message's last frame is due on the device's clock as the host receives it
(followed every tick: ``sample_clock``), and it stamps sample n ``epoch + n dt`` in ROS
time, the device's sample times as this host saw them (module doc of
``eha_sim.device.udp_driver``).  The device's limit interventions, which it reports per
sample, count on this node's safety counters.

It reads the plant-side parameters of the shared schema's ``eha_sim`` section (``rate_hz``,
``samples_per_message``, ``command_delay``, ``joint_name``, ``A`` to turn the measured
pressure into the effort, ``i_max``) plus the safety parameters and its own:

* ``device_host``, ``device_port`` — where the actuator listens (UDP);
* ``sensor_timeout`` — no valid sensor frame for this long is a driver fault [s];
* ``connect_timeout`` — how long one attempt to reach the device waits at start-up [s]; the
  node keeps retrying (an error log line each time) and never exits for a missing device.

``eha run --plant emulator`` starts it as ``eha_sim`` (``-r __node:=eha_sim``) next to
``eha_emulator``; standalone::

    eha_emulator --params config/eha.yaml --port 47800 &
    eha_driver_node --ros-args --params-file config/eha.yaml -p device_port:=47800
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from eha_control.params.node_local import DRIVER_EXTRAS
from eha_control.ros.runtime import run_node
from eha_sim.driver import Driver
from eha_sim.ros.sim_node import EXTRAS, PlantNode
from eha_sim.device.udp_driver import UdpDriver

__all__ = ['DRIVER_EXTRAS', 'DriverNode', 'main']


class DriverNode(PlantNode):
    """``PlantNode`` over ``UdpDriver``: the device's sample clock, numbering and limits."""

    kind = 'driver'

    def __init__(self, args: Sequence[str] | None = None, **kwargs: Any) -> None:
        super().__init__(args, node_name='eha_driver', extras=EXTRAS + DRIVER_EXTRAS,
                         **kwargs)

    def make_driver(self, values: dict[str, Any]) -> Driver:
        """The UDP device; its limit reports count on this node's safety layer."""
        x = self.extra
        return UdpDriver(x['device_host'], x['device_port'], rate_hz=values['rate_hz'],
                         batch=int(values['samples_per_message']),
                         sensor_timeout_s=x['sensor_timeout'],
                         connect_timeout_s=x['connect_timeout'], safety=self.safety)

    @property
    def udp(self) -> UdpDriver:
        """The driver, typed."""
        driver = self.driver
        assert isinstance(driver, UdpDriver)
        return driver

    def start_sample_clock(self) -> int:
        """Adopt the device's numbering and clock (``UdpDriver.start``)."""
        return self.udp.start()

    def sample_clock(self) -> int:
        """The device's clock as this host receives it (``UdpDriver.epoch_mono_ns``)."""
        return self.udp.epoch_mono_ns

    def describe(self) -> str:
        return f'UDP actuator at {self.extra["device_host"]}:{self.extra["device_port"]}'

    def summary(self) -> dict[str, Any]:
        s = super().summary()
        s.update({f'device_{k}': v for k, v in self.udp.stats().items()})
        return s


def main(args: list[str] | None = None) -> int:
    return run_node(lambda args: DriverNode(args=args), args, 'eha_driver')


if __name__ == '__main__':
    sys.exit(main())
