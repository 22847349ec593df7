"""The driver contract: what a hardware author implements to put a real actuator on the bus.

A driver talks to a *device* that runs the sample clock and applies commands as horizons
(``eha_sim.horizon``): it keeps the newest horizons, applies each sample's element, and falls
back to 0 A, latched, when none covers a sample (the watchdog lives in the device, since a
device's watchdog does not stall with its host).  Everything else — the contract topics
(``joint_state_series``, ``applied_current``, ``valve_command``, ``estop``), message
validation, the e-stop latch, fault handling and ``/diagnostics`` — is the shared plant node
``eha_sim.ros.sim_node.PlantNode``, the same code for the simulation (``SimDriver`` below) and
for every hardware driver (``eha_sim.device.udp_driver``).

The node calls, from one thread:

* ``send(horizon)``: forward a checked, saturated horizon (``eha_sim.horizon.Horizon``:
  currents for consecutive samples, the sample it answers, its receipt time).  Raise
  ``DriverError`` if it cannot be delivered.
* ``read(until)`` -> ``list[Reading]``: every sample the device has measured since the last
  call, up to sample ``until`` (the node's sample clock: the samples due by now), each with
  the current the device applied over it and where that came from.  A device that has no
  new sample yet returns ``[]``; raise ``DriverError`` when it cannot be read.  A device
  without a velocity sensor differentiates the position itself (``Differentiator``).
* ``safe()``: best effort 0 A, latched in the device until ``enable()`` (a fault, the e-stop,
  shutdown); must never raise.  ``enable()`` leaves it.

``open()`` once before the first sample (raise ``DriverError`` if the device is absent),
``close()`` once at the end.  ``Reading.faults`` reports faults the device itself detected
(the node treats them like a ``DriverError``).  Pure Python: no rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from eha_sim.horizon import Horizon, HorizonBuffer
from eha_sim.plant import Plant, PlantConfig
from eha_sim.safety import SafetyLayer

__all__ = ['Differentiator', 'Driver', 'DriverError', 'Reading', 'SimDriver']


class DriverError(RuntimeError):
    """The device cannot be read or written (disconnected, timed out, bad frame, ...)."""


@dataclass(frozen=True)
class Reading:
    """One sample as the device measured it, and what it applied over it."""

    k: int  #: sample index (the device's clock)
    x1: float  #: position [m]
    x2: float  #: velocity [m/s]
    x3: float  #: load pressure [Pa]
    applied: float = 0.0  #: current applied over [t_k, t_{k+1}) [A]
    source: int = 3  #: where it came from (``eha_sim.horizon`` codes; 3 = idle)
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

    def send(self, horizon: Horizon) -> None: ...

    def read(self, until: int) -> list[Reading]: ...

    def safe(self) -> None: ...

    def enable(self) -> None: ...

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
    """The simulated actuator: ``eha_sim.plant.Plant`` behind a device that applies horizons.

    ``read(until)`` plays the device for every sample up to ``until``: at each sample k it
    measures, takes the current of the newest horizon covering k at its sample time
    (``time_of(k)``, the device's clock; ``None`` in lockstep: every horizon has arrived),
    passes it through the safety layer's per-sample limits and integrates one period.  So the
    samples a stalled host process slept through get what a device would have applied.
    """

    supports_lockstep = True

    def __init__(self, cfg: PlantConfig, device: HorizonBuffer, safety: SafetyLayer,
                 time_of: Callable[[int], int | None]) -> None:
        self.plant = Plant(cfg)
        self.device = device
        self.safety = safety
        self.time_of = time_of

    @property
    def cfg(self) -> PlantConfig:
        """The plant's configuration."""
        return self.plant.cfg

    def reconfigure(self, cfg: PlantConfig) -> None:
        """New parameters, same state (and the same noise stream if its config is equal)."""
        plant = Plant(cfg)
        plant.x, plant.k = self.plant.x, self.plant.k
        if cfg.noise == self.plant.cfg.noise:
            plant.noise = self.plant.noise
        self.plant = plant

    def open(self) -> None:
        """Nothing to open."""

    def send(self, horizon: Horizon) -> None:
        """The device takes the horizon (with its receipt time)."""
        self.device.receive(horizon.answered, horizon.first, horizon.currents, horizon.rx_ns)

    def read(self, until: int) -> list[Reading]:
        """Measure, apply and integrate every sample from the next one to ``until``."""
        p, device, safety, time_of = self.plant, self.device, self.safety, self.time_of
        out = []
        while p.k <= until:
            k = p.k
            x = p.x
            t = p.t
            y1, y2, y3 = p.measure()
            u, source = device.current_for(k, time_of(k))
            u = safety.limit(u, y1, y2)
            out.append(Reading(k, y1, y2, y3, u, source,
                               (x[0], x[1], x[2], p.cfg.load.amplitude(t), p.tau_l(t, x[0]))))
            p.advance(u)
        return out

    def safe(self) -> None:
        """0 A from the next sample on, latched until ``enable``."""
        self.device.disable()

    def enable(self) -> None:
        """Apply horizons again."""
        self.device.enable()

    def close(self) -> None:
        """Nothing to close."""
