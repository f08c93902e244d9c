"""keep_freed_memory: freed blocks of a few tens of MB are reused, not faulted in again."""
from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap

import pytest

from st3d_plugin.malloc import keep_freed_memory


def _has_glibc_mallopt() -> bool:
    try:
        ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return True


pytestmark = pytest.mark.skipif(not _has_glibc_mallopt(), reason="no glibc mallopt here")

_PROGRAM = textwrap.dedent("""
    import ctypes, sys
    import numpy as np
    from st3d_plugin.malloc import keep_freed_memory

    class MallInfo2(ctypes.Structure):  # glibc >= 2.33
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
            "uordblks", "fordblks", "keepcost")]

    mallinfo2 = ctypes.CDLL(None).mallinfo2
    mallinfo2.restype = MallInfo2
    if sys.argv[1] == "kept":
        assert keep_freed_memory()
    peaks = []
    for _ in range(3):  # a step's 40 MB map (the main job's 4 x 384 x 80 x 80), then freed
        array = np.ones(40 << 18, dtype=np.float32)
        info = mallinfo2()
        peaks.append((info.hblkhd, info.arena))
        del array
    print(" ".join(f"{mapped},{heap}" for mapped, heap in peaks))
""")


def _blocks(mode: str) -> list:
    """(bytes in mmapped blocks, heap bytes) with each 40 MB array alive."""
    out = subprocess.run([sys.executable, "-c", _PROGRAM, mode], capture_output=True,
                         text=True, check=True)
    return [tuple(int(v) for v in pair.split(",")) for pair in out.stdout.split()]


def test_a_freed_map_is_reused_instead_of_mapped_again():
    size = 40 << 20
    # by default glibc maps each 40 MB block on its own and unmaps it on free: every step's
    # map is zero-filled page by page again
    assert all(mapped >= size for mapped, _ in _blocks("default"))
    kept = _blocks("kept")
    assert all(mapped < size for mapped, _ in kept)  # from the heap ...
    assert kept[0][1] >= size and kept[1][1] == kept[0][1] == kept[2][1]  # ... and reused


def test_idempotent():
    assert keep_freed_memory() and keep_freed_memory()


def test_the_trainer_keeps_freed_memory_on_the_cpu(monkeypatch):
    import torch

    from st3d_plugin.engine import trainer as trainer_module

    calls = []
    monkeypatch.setattr(trainer_module, "keep_freed_memory", lambda: calls.append(1) or True)
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    trainer_module.Trainer(model, optimizer, None, [], 1, progress=False)
    assert calls == [1]
