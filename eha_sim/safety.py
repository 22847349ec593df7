"""The plant side's safety layer: what stands between a ``valve_command`` and the valve.

Pure Python (no rclpy), shared by every plant node (the sim and every hardware driver go
through the same ``SafetyLayer``; ``eha_sim.ros.sim_node.PlantNode`` owns one) and by the
devices that apply the horizons (the sim's ``SimDriver``, the UDP device emulator).

Commands are horizons (``eha_sim.horizon``): the node checks each one with ``admit`` before
it forwards it to the device, and the device passes every sample's current through
``limit``.  The watchdog is the device's (``HorizonBuffer``: a sample no fresh horizon covers
gets 0 A, latched), because a device's watchdog does not stall with its host.

``admit(currents)`` (host, per command):

1. **driver fault** (``fault()``; cleared by ``clear_fault()`` after ``fault_holdoff_s``
   without a new one) and
2. **e-stop** (``estop(True)``, latched until ``reset_estop()`` succeeds, only when the
   e-stop input is no longer asserted): the command is refused (the node puts the device in
   its safe state: 0 A until enabled again);
3. **current saturation** of every element at +-``i_max``.

``limit(u, x1, x2)`` (device, per sample, with the measured position and velocity):

4. **current saturation** at +-``i_max``;
5. **position soft limits**: at or beyond ``position_max`` (``position_min``) a current that
   drives further out (u > 0, resp. u < 0) is refused (0 A); currents back inside pass;
6. **velocity limit**: beyond +-``velocity_limit`` a current in the direction of motion is
   refused (0 A).

Every intervention is counted (``counters``); ``status()`` gives the state for
``/diagnostics``.  A positive current drives x1 positive (it raises the load pressure x3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

__all__ = ['Counters', 'SafetyConfig', 'SafetyLayer']


@dataclass(frozen=True)
class SafetyConfig:
    """The limits of one plant (the plant node's safety parameters)."""

    i_max: float = 0.05  #: current saturation [A]
    command_timeout_s: float = 0.01  #: a horizon older than this covers no sample [s]
    safe_current: float = 0.0  #: current of an uncovered sample (watchdog) [A]
    position_min: float = -0.045  #: soft limit [m]
    position_max: float = 0.045  #: soft limit [m]
    velocity_limit: float = 0.5  #: [m/s]
    fault_holdoff_s: float = 0.5  #: a driver fault holds 0 A this long after its last report
    watchdog: bool = True  #: false in lockstep (the sim waits for every command there)


@dataclass
class Counters:
    """What the safety layer did, by kind."""

    limited: int = 0  #: samples passed through limit()
    saturated: int = 0  #: samples and horizon elements clipped at i_max
    position_limited: int = 0
    velocity_limited: int = 0
    refused_estop: int = 0  #: commands refused while the e-stop was latched
    refused_fault: int = 0  #: commands refused during a driver fault
    driver_faults: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        """The counters flat, ``rejected`` by reason and in total."""
        out = {k: v for k, v in self.__dict__.items() if k != 'rejected'}
        out['rejected_total'] = sum(self.rejected.values())
        for k, v in sorted(self.rejected.items()):
            out[f'rejected_{k}'] = v
        return out


class SafetyLayer:
    """E-stop latch, fault state and limits of one plant (see the module doc)."""

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self.counters = Counters()
        self.estopped = False
        self.estop_asserted = False
        self.fault_text: str | None = None
        self._fault_ns = 0
        self.flags = ''  #: what limited the last sample ('' = passed through)

    # -- inputs ----------------------------------------------------------------------
    def reject(self, reason: str) -> int:
        """Count a rejected message; returns the count for this reason."""
        n = self.counters.rejected.get(reason, 0) + 1
        self.counters.rejected[reason] = n
        return n

    def estop(self, asserted: bool) -> bool:
        """E-stop input; True if this latches the e-stop (a new stop)."""
        self.estop_asserted = asserted
        if asserted and not self.estopped:
            self.estopped = True
            return True
        return False

    def reset_estop(self) -> tuple[bool, str]:
        """Clear a latched e-stop (refused while the input is still asserted)."""
        if self.estop_asserted:
            return False, 'e-stop still asserted: publish estop data=false first'
        if not self.estopped:
            return True, 'e-stop was not latched'
        self.estopped = False
        return True, 'e-stop reset: commands are applied again'

    def fault(self, text: str, now_ns: int) -> bool:
        """A driver fault; True if it is a new one (not the one already active)."""
        new = self.fault_text is None
        self.fault_text = text
        self._fault_ns = now_ns
        if new:
            self.counters.driver_faults += 1
        return new

    def clear_fault(self, now_ns: int) -> bool:
        """Driver healthy again: clears the fault after the hold-off; True when cleared."""
        if self.fault_text is None:
            return False
        if now_ns - self._fault_ns < self.cfg.fault_holdoff_s * 1e9:
            return False
        self.fault_text = None
        return True

    @property
    def holding(self) -> bool:
        """True while the plant must stay in its safe state (e-stop latched or a fault)."""
        return self.estopped or self.fault_text is not None

    # -- commands and samples --------------------------------------------------------
    def admit(self, currents: Sequence[float]) -> list[float] | None:
        """A horizon to forward to the device, saturated; None while the plant holds its
        safe state (e-stop, fault: counted)."""
        c = self.counters
        if self.fault_text is not None:
            c.refused_fault += 1
            return None
        if self.estopped:
            c.refused_estop += 1
            return None
        lim = self.cfg.i_max
        out = []
        for u in currents:
            if u > lim or u < -lim:
                u = lim if u > 0.0 else -lim
                c.saturated += 1
            out.append(u)
        return out

    def limit(self, u: float, x1: float, x2: float) -> float:
        """The current to write for one sample (device side: saturation, position and
        velocity limits at the measured x1, x2)."""
        cfg, c = self.cfg, self.counters
        c.limited += 1
        flags = ''
        lim = cfg.i_max
        if u > lim or u < -lim:
            u = lim if u > 0.0 else -lim
            c.saturated += 1
            flags = 'saturated'
        if (u > 0.0 and x1 >= cfg.position_max) or (u < 0.0 and x1 <= cfg.position_min):
            u = 0.0
            c.position_limited += 1
            flags = 'position_limit'
        if (u > 0.0 and x2 > cfg.velocity_limit) or (u < 0.0 and x2 < -cfg.velocity_limit):
            u = 0.0
            c.velocity_limited += 1
            flags = 'velocity_limit'
        self.flags = flags
        return u

    def state(self) -> str:
        """'fault', 'estop' or 'ok'."""
        if self.fault_text is not None:
            return 'fault'
        if self.estopped:
            return 'estop'
        return 'ok'

    def status(self) -> dict[str, object]:
        """The state and every counter, for ``/diagnostics`` and the run summary."""
        out: dict[str, object] = {'safety_state': self.state()}
        out.update(self.counters.as_dict())
        out['estop_latched'] = self.estopped
        out['estop_asserted'] = self.estop_asserted
        out['fault'] = self.fault_text or ''
        return out
