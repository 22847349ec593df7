"""The contract's exception and the two checks every reader makes."""

from __future__ import annotations

import math
from typing import Any

__all__ = ['ContractError', 'joint_index', 'require_finite']


class ContractError(ValueError):
    """A message does not honour the contract (wrong joint, length, non-finite value, ...)."""


def require_finite(values: Any, what: str) -> None:
    """``ContractError`` naming ``what`` unless every value is finite."""
    for v in values:
        if not math.isfinite(v):
            msg = f'{what}: non-finite value {v!r}'
            raise ContractError(msg)


def joint_index(names: Any, joint: str, what: str) -> int:
    """Index of ``joint`` in ``names``, else ``ContractError`` naming ``what``."""
    try:
        return list(names).index(joint)
    except ValueError:
        msg = f'{what}: joint {joint!r} not in {list(names)!r}'
        raise ContractError(msg) from None
