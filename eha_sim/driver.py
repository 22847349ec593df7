"""The driver contract: what a hardware author implements to put a real actuator on the bus.

A driver only talks to the device.  Everything else — the sample clock, the contract topics
(``joint_states``, ``applied_current``, ``valve_command``, ``estop``), message validation,
the command watchdog, current/position/velocity limits, the e-stop latch, fault handling and
``/diagnostics`` — is the shared plant node ``eha_sim.ros.sim_node.PlantNode``, the same code for
the simulation (``SimDriver`` below) and for every hardware driver (``eha_sim.device.udp_driver``).

Per sample (``rate_hz``) the node calls, from one thread:

1. ``read()`` -> ``Reading``: the sensors *now* (position [m], velocity [m/s], load pressure
   [Pa]).  A device without a velocity sensor differentiates the position itself
   (``Differentiator``).  Raise ``DriverError`` when there is no valid, fresh reading.
2. ``write(current)``: the valve current [A] to apply from now until the next ``write`` —
   already limited and watchdog-checked by the node.  Raise ``DriverError`` if it cannot be
   delivered.
3. ``safe()``: best effort 0 A (called on a fault and at shutdown); must never raise.

``open()`` once before the first sample (raise ``DriverError`` if the device is absent),
``close()`` once at the end.  ``Reading.faults`` reports faults the device itself detected
(the node treats them like a ``DriverError``).  Pure Python: no rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from eha_sim.plant import Plant, PlantConfig

__all__ = ['Differentiator', 'Driver', 'DriverError', 'Reading', 'SimDriver']


class DriverError(RuntimeError):
    """The device cannot be read or written (disconnected, timed out, bad frame, ...)."""


@dataclass(frozen=True)
class Reading:
    x1: float  #: position [m]
    x2: float  #: velocity [m/s]
    x3: float  #: load pressure [Pa]
    #: noise-free (x1, x2, x3, mL, tau_L) where the device knows it (sim, emulator); None
    #: for real hardware (then no ``sim/ground_truth`` is published)
    truth: tuple[float, float, float, float, float] | None = None
    faults: tuple[str, ...] = ()  #: faults the device reports (empty: healthy)


@runtime_checkable
class Driver(Protocol):
    """One actuator (see the module doc for the call sequence)."""

    #: True only for drivers that can wait for every command (simulations): lockstep mode
    supports_lockstep: bool

    def open(self) -> None: ...

    def read(self) -> Reading: ...

    def write(self, current: float) -> None: ...

    def safe(self) -> None: ...

    def close(self) -> None: ...


class Differentiator:
    """Velocity from position samples: backward difference through a first-order low-pass
    (cut-off ``cutoff_hz``), for a device without a velocity sensor."""

    def __init__(self, rate_hz: float, cutoff_hz: float = 100.0) -> None:
        self.dt = 1.0 / rate_hz
        self.a = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * self.dt)
        self._x: float | None = None
        self.v = 0.0

    def __call__(self, x: float) -> float:
        if self._x is not None:
            self.v += self.a * ((x - self._x) / self.dt - self.v)
        self._x = x
        return self.v


class SimDriver:
    """The simulated actuator: ``eha_sim.plant.Plant`` behind the driver contract.

    ``read()`` is the measurement of the current sample, ``write(u)`` integrates one sample
    period with ``u`` held (so the sim's time advances one sample per ``write``).
    """

    supports_lockstep = True

    def __init__(self, cfg: PlantConfig) -> None:
        self.plant = Plant(cfg)
        self._y = self.plant.measure()

    @property
    def cfg(self) -> PlantConfig:
        return self.plant.cfg

    def reconfigure(self, cfg: PlantConfig) -> None:
        """New parameters, same state (and the same noise stream if its config is equal)."""
        plant = Plant(cfg)
        plant.x, plant.k = self.plant.x, self.plant.k
        if cfg.noise == self.plant.cfg.noise:
            plant.noise = self.plant.noise
        self.plant = plant

    def open(self) -> None:
        pass

    def read(self) -> Reading:
        p = self.plant
        x = p.x
        t = p.t
        y = self._y
        return Reading(y[0], y[1], y[2],
                       (x[0], x[1], x[2], p.cfg.load.amplitude(t), p.tau_l(t, x[0])))

    def write(self, current: float) -> None:
        self.plant.advance(current)
        self._y = self.plant.measure()

    def safe(self) -> None:
        pass

    def close(self) -> None:
        pass
