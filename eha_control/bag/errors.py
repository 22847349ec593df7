"""The bag room's one exception."""

from __future__ import annotations

__all__ = ['BagError']


class BagError(RuntimeError):
    """A bag cannot be written, read or repaired (the message says which file and why)."""
