"""The plant side's safety layer: what stands between a ``valve_command`` and the valve.

Pure Python (no rclpy), shared by every plant node (the sim and every hardware driver go
through the same ``SafetyLayer``; ``eha_sim.ros.sim_node.PlantNode`` calls it once per sample).

Per sample the node calls ``apply(u_cmd, x1, x2, now_ns)`` with the newest command current,
the *measured* position and velocity of the sample and the steady-clock time; it returns the
current to write to the valve.  In this order:

1. **driver fault** (``fault()``; cleared by ``clear_fault()`` after ``fault_holdoff_s``
   without a new one): 0 A.
2. **e-stop** (``estop(True)``, latched): 0 A until ``reset_estop()`` succeeds (only when the
   e-stop input is no longer asserted).
3. **command watchdog** (steady clock, judged by *receipt* time, fed by ``command_received``):
   no valid command for ``command_timeout_s`` -> ``safe_current`` (default 0 A), latched until
   a valid command *answering a sample at or after the trip* arrives (``sample_ns``): a
   command the controller sent before it, taken from the queue after the trip (a stalled
   plant process, or a dead controller's last messages), proves nothing about the controller
   now and does not clear it.  Armed by the first valid command (before it: 0 A).
4. **current saturation** at +-``i_max``.
5. **position soft limits**: at or beyond ``position_max`` (``position_min``) a current that
   drives further out (u > 0, resp. u < 0) is refused (0 A); currents back inside pass.
6. **velocity limit**: beyond +-``velocity_limit`` a current in the direction of motion is
   refused (0 A).

Every intervention is counted (``counters``); ``status()`` gives the state for
``/diagnostics``.  A positive current drives x1 positive (it raises the load pressure x3).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ['SafetyConfig', 'SafetyLayer']


@dataclass(frozen=True)
class SafetyConfig:
    i_max: float = 0.05  #: current saturation [A]
    command_timeout_s: float = 0.005  #: watchdog: longest gap between valid commands [s]
    safe_current: float = 0.0  #: current while the watchdog is tripped [A]
    position_min: float = -0.045  #: soft limit [m]
    position_max: float = 0.045  #: soft limit [m]
    velocity_limit: float = 0.5  #: [m/s]
    fault_holdoff_s: float = 0.5  #: a driver fault holds 0 A this long after its last report
    watchdog: bool = True  #: false in lockstep (the sim waits for every command there)


@dataclass
class Counters:
    written: int = 0  #: samples passed through apply()
    saturated: int = 0
    position_limited: int = 0
    velocity_limited: int = 0
    watchdog_trips: int = 0  #: transitions into the tripped state
    watchdog_samples: int = 0  #: samples written at safe_current
    stale_after_trip: int = 0  #: commands for samples before a trip, taken after it (ignored)
    estop_samples: int = 0
    fault_samples: int = 0
    driver_faults: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        out = {k: v for k, v in self.__dict__.items() if k != 'rejected'}
        out['rejected_total'] = sum(self.rejected.values())
        for k, v in sorted(self.rejected.items()):
            out[f'rejected_{k}'] = v
        return out


class SafetyLayer:
    """Watchdog, e-stop latch, limits and fault state of one plant (see the module doc)."""

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self.counters = Counters()
        self.last_rx_ns: int | None = None  #: steady time of the last valid command
        self.tripped = False
        self.trip_ns: int | None = None  #: when the watchdog last tripped
        self.trip_sample_ns: int | None = None  #: the sample being written then (its stamp)
        self.last_sample_ns: int | None = None  #: stamp of the last command taken
        self.last_trip_latency_s: float | None = None  #: trip time - last receipt
        self.estopped = False
        self.estop_asserted = False
        self.fault_text: str | None = None
        self._fault_ns = 0
        self.flags = ''  #: what limited the last sample ('' = passed through)

    # -- inputs ----------------------------------------------------------------------
    def command_received(self, now_ns: int, sample_ns: int | None = None) -> bool:
        """A valid command arrived (steady clock ``now_ns``) for the sample stamped
        ``sample_ns``; True if this ends a watchdog trip.  While tripped, a command for a
        sample before the trip's (sent before it) changes nothing and returns False."""
        if self.tripped:
            trip = self.trip_sample_ns
            if sample_ns is not None and trip is not None and sample_ns < trip:
                self.counters.stale_after_trip += 1
                return False
            self.last_rx_ns, self.last_sample_ns = now_ns, sample_ns
            self.tripped = False
            return True
        self.last_rx_ns, self.last_sample_ns = now_ns, sample_ns
        return False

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

    # -- the sample ------------------------------------------------------------------
    def apply(self, u: float, x1: float, x2: float, now_ns: int,
              sample_ns: int | None = None) -> float:
        """Current to write for the sample stamped ``sample_ns`` (the newest one published;
        see the module doc for the order)."""
        cfg, c = self.cfg, self.counters
        c.written += 1
        if self.fault_text is not None:
            c.fault_samples += 1
            self.flags = 'fault'
            return 0.0
        if self.estopped:
            c.estop_samples += 1
            self.flags = 'estop'
            return 0.0
        flags = ''
        if cfg.watchdog:
            if self.last_rx_ns is None:
                self.flags = 'waiting'
                return 0.0
            if self.tripped or now_ns - self.last_rx_ns > cfg.command_timeout_s * 1e9:
                if not self.tripped:
                    self.tripped = True
                    self.trip_ns = now_ns
                    self.trip_sample_ns = sample_ns
                    self.last_trip_latency_s = (now_ns - self.last_rx_ns) * 1e-9
                    c.watchdog_trips += 1
                c.watchdog_samples += 1
                u = cfg.safe_current
                flags = 'watchdog'
        lim = cfg.i_max
        if u > lim or u < -lim:
            u = lim if u > 0.0 else -lim
            c.saturated += 1
            flags = flags or 'saturated'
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
        if self.fault_text is not None:
            return 'fault'
        if self.estopped:
            return 'estop'
        if self.tripped:
            return 'watchdog'
        if self.cfg.watchdog and self.last_rx_ns is None:
            return 'waiting for commands'
        return 'ok'

    def status(self) -> dict[str, object]:
        out: dict[str, object] = {'safety_state': self.state()}
        out.update(self.counters.as_dict())
        out['watchdog_tripped'] = self.tripped
        out['last_trip_latency_s'] = self.last_trip_latency_s
        out['last_trip_sample_ns'] = self.trip_sample_ns
        out['last_command_sample_ns'] = self.last_sample_ns
        out['estop_latched'] = self.estopped
        out['estop_asserted'] = self.estop_asserted
        out['fault'] = self.fault_text or ''
        return out
