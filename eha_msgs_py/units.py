"""Conversions between the model's state and the numbers on the wire — pure Python.

The contract carries the load pressure as the hydraulic force ``effort = A * x3`` [N] on
``joint_states``, so any JointState consumer sees a force; the controller recovers
``x3 = effort / A`` with its model's area.  The offline simulator applies the very same
two conversions, so a lockstep ROS run and ``eha sim`` see bit-identical numbers.
"""

from __future__ import annotations

__all__ = ['force_from_pressure', 'pressure_from_force']


def force_from_pressure(area: float, x3: float) -> float:
    """Hydraulic force A * x3 [N] from load pressure [Pa] and piston area [m^2]."""
    return area * x3


def pressure_from_force(area: float, force: float) -> float:
    """Load pressure [Pa] from hydraulic force [N] and piston area [m^2]."""
    return force / area
