"""The checks every beam labelling method shares: a usable beam count, no beam left empty.

A module of its own so that the registry (``labelling``) and the offset-lines fit, which the
registry imports, both use them without importing each other.
"""
from __future__ import annotations

import numpy as np

from st3d_plugin.errors import InputError


def check_num_beams(num_beams: int, n_points: int, source: str) -> None:
    """``num_beams`` a positive integer, no larger than the number of points."""
    if isinstance(num_beams, bool) or not isinstance(num_beams, (int, np.integer)) or num_beams < 1:
        raise InputError(f"{source}: num_beams={num_beams!r} should be a positive integer")
    if n_points < num_beams:
        raise InputError(f"{source}: {n_points} points are fewer than num_beams={num_beams}")


def empty_beams(labels: np.ndarray, num_beams: int) -> np.ndarray:
    """The beams (0 = lowest) that no point was given."""
    return np.flatnonzero(np.bincount(labels, minlength=num_beams) == 0)


def check_no_empty_beams(labels: np.ndarray, num_beams: int, source: str, method: str) -> None:
    """A labelling that leaves a beam empty has failed: the scan shows fewer beams."""
    empty = empty_beams(labels, num_beams)
    if empty.size:
        raise InputError(f"{source}: method {method!r} left {empty.size} of num_beams={num_beams} "
                         f"beams empty (first: beam {int(empty[0])}); the scan cannot support "
                         "that many beams")
