"""The predicates a config value is checked with, in one place for every key table.

Each is the ``check`` of a ``config.resolve_keys`` spec ``(default, check, what it wants)``, or a
piece of one. Numbers are Python or numpy numbers, never bools or strings: YAML reads ``'0.5'``
and ``1e-3`` as strings, and ``True`` would pass as 1. Bounds are inclusive.
"""
from __future__ import annotations

import numbers
from typing import Any, Optional


def is_number(value: Any, low: Optional[float] = None, high: Optional[float] = None) -> bool:
    """A real number (not a bool), within ``[low, high]`` where given."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) \
        and (low is None or value >= low) and (high is None or value <= high)


def is_int(value: Any, low: Optional[int] = None) -> bool:
    """An integer (not a bool), ``>= low`` where given."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) \
        and (low is None or value >= low)


def is_bool(value: Any) -> bool:
    """A YAML bool: the string 'False' would be truthy."""
    return isinstance(value, bool)


def is_list(value: Any) -> bool:
    return isinstance(value, (list, tuple))


def is_name(value: Any) -> bool:
    """A non-empty string (a profile, a mode, a path)."""
    return isinstance(value, str) and bool(value)


def is_optional_name(value: Any) -> bool:
    """None or a non-empty string."""
    return value is None or is_name(value)
