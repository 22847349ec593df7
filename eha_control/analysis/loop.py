"""The offline closed loop, one implementation for one run (floats) and for N runs (arrays).

The loop timing is the live loop's (``LoopTiming``): the plant sends its samples ``batch`` at a
time; after the newest sample e of a message the controller plans ``horizon`` currents from
sample e + ``delay`` on, and the device applies, at each sample, the element of the newest
horizon that covers it (``eha_sim.horizon.HorizonBuffer``).  Offline every command arrives
in time, so lockstep runs of the nodes equal this loop sample for sample.  With batch = 1 and
horizon = 1 it is the classic loop: the command computed from sample k acts over
[t_{k+delay}, t_{k+delay+1}).

``run_loop`` drives a plant side (``ScalarPlant`` or ``BatchPlant``: measure, advance) and a
controller built for the same backend, and hands every sample to a recorder.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from eha_control.core.controller import Controller
from eha_control.core.reference import Reference
from eha_sim.horizon import HorizonBuffer
from eha_sim.plant import Plant

__all__ = ['LoopTiming', 'PlantSide', 'ScalarPlant', 'run_loop']


@dataclass(frozen=True)
class LoopTiming:
    """Samples per message, the command deadline and the horizon length [samples]."""

    delay: int  #: d: the horizon answering a message with newest sample e starts at e + d
    batch: int = 1  #: M: samples per message
    horizon: int = 1  #: H: currents per command

    def __post_init__(self) -> None:
        if self.delay < 0 or self.batch < 1 or self.horizon < 1:
            msg = (f'loop timing needs delay >= 0, samples_per_message >= 1, horizon >= 1; '
                   f'got {self.delay}, {self.batch}, {self.horizon}')
            raise ValueError(msg)
        if self.horizon < self.batch:
            msg = (f'eha_controller.horizon = {self.horizon} is shorter than '
                   f'eha_sim.samples_per_message = {self.batch}: the samples between two '
                   'commands would be uncovered')
            raise ValueError(msg)

    @classmethod
    def from_params(cls, params: dict[str, dict[str, Any]], delay: int | None = None
                    ) -> LoopTiming:
        """The timing a params set describes (``delay`` overrides ``command_delay``)."""
        sim, ctl = params['eha_sim'], params['eha_controller']
        return cls(int(sim['command_delay']) if delay is None else int(delay),
                   int(sim.get('samples_per_message', 1)), int(ctl.get('horizon', 1)))


class PlantSide(Protocol):
    """What ``run_loop`` needs of the plant side (one run or a batch)."""

    def measure(self) -> tuple[Any, Any, Any]: ...

    def advance(self, u: Any) -> None: ...

    def stop(self) -> bool: ...


class ScalarPlant:
    """One ``eha_sim.plant.Plant``; the run stops once the state has left its envelope."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.diverged_at: int | None = None

    def measure(self) -> tuple[float, float, float]:
        """The sensors at the current sample."""
        return self.plant.measure()

    def advance(self, u: float) -> None:
        """One sample period with ``u`` held."""
        self.plant.advance(u)

    def stop(self) -> bool:
        """True once the state is non-finite or out of the envelope (|x1| >= 1 m,
        |x3| >= 10 Ps): the run ends at this sample."""
        x1, _x2, x3 = self.plant.x
        if math.isfinite(x1) and abs(x1) < 1.0 and abs(x3) < 10 * self.plant.cfg.params.Ps:
            return False
        self.diverged_at = self.plant.k
        return True


def run_loop(plant: PlantSide, ctrl: Controller, reference: Reference, timing: LoopTiming,
             n: int, areas: tuple[Any, float],
             record: Callable[[int, tuple[Any, Any, Any], Any, int], None],
             device: HorizonBuffer | None = None) -> int:
    """Run ``n`` samples; ``record(k, y, u, source)`` sees each one (the measured state the
    controller got, the current applied over [t_k, t_k+1) and its ``HorizonBuffer`` source)
    before the plant moves on.  ``areas`` = (plant A, model A): the measured pressure reaches
    the controller as the force the plant's sensor reports (``joint_states`` effort), read
    with the model's area.  ``device``: the device's buffer, holding horizons already (``eha
    check``'s map starts mid-run); default an empty one.  Returns the samples run."""
    a_plant, a_model = areas
    batch, delay, horizon = timing.batch, timing.delay, timing.horizon
    if device is None:
        device = HorizonBuffer(delay, batch, zero=ctrl.backend.full(ctrl.n, 0.0))
    sample = reference.sample
    # observer_hold_correction: the reference acceleration at each sample's own time, the
    # point the controller node takes from its reference buffer (the same float k dt)
    accel, dt = ctrl.hold_kappa != 0.0, ctrl.dt
    for k in range(n):
        y1, y2, y3 = plant.measure()
        y3 = (a_plant * y3) / a_model  # force_from_pressure, then pressure_from_force
        ctrl.observe(y1, y2, y3, accel=sample(k * dt)[2] if accel else None)
        if (k + 1) % batch == 0:  # the newest sample of a message: the controller answers
            currents = ctrl.plan([sample(t) for t in ctrl.ref_times(horizon)])
            device.receive(k, k + delay, currents, 0)
        u, source = device.current_for(k)
        record(k, (y1, y2, y3), u, source)
        if plant.stop():
            return k + 1
        if k < n - 1:
            plant.advance(u)
    return n
