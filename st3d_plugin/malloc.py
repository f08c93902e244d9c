"""Keep freed memory in glibc's heap, so a loop that frees and re-allocates the same large
arrays every step (a training step, a folder of sweeps) reuses it instead of faulting it in
again.

glibc maps blocks above its mmap threshold (raised as blocks are freed, to 32 MB at most) on
their own and hands them back to the kernel on ``free``, and trims the heap's free top beyond
twice that; each new block is then zero-filled page by page on first touch. A training step of
the main job frees and re-allocates maps of 40 MB (4 x 384 x 80 x 80), every step; a
distillation step, whose frozen teacher allocates another set, paid most
(docs/distillation.md, "Cost"). Values are unchanged; nothing happens where the C library is
not glibc.
"""
from __future__ import annotations

import ctypes

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 64 << 20  # blocks under 64 MB come from the heap
TRIM_THRESHOLD_BYTES = 256 << 20  # up to 256 MB of freed heap is kept for reuse


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (idempotent); False where
    there is no glibc ``mallopt`` or it refused."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # no C library by that name, or no mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mmap_set = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    trim_set = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    return bool(mmap_set and trim_set)
