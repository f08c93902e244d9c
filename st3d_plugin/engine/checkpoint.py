"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)`` only.

Reading allows numpy scalars and dtypes besides tensors (:func:`numpy_scalar_globals`):
OpenPCDet / ST3D checkpoints hold them in their optimiser state (adam_onecycle's learning rate
and momenta are numpy float64), and nothing else numpy can build is allowed.

A training checkpoint holds what an exact resume needs: model, optimiser, schedule, epoch and
iteration, every hook's state and the random-number states (as tensors, so nothing is pickled).
Keys follow OpenPCDet (``model_state``, ``optimizer_state``, ``epoch``, ``it``) so a model saved
here loads there and back. Besides ``checkpoint_epoch_N.pth`` a run may hold OpenPCDet's
``latest_model.pth``, written by time inside an epoch; resume takes whichever is further on.
"""
from __future__ import annotations

import logging
import pickle
import random
import re
import zipfile
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike, atomic_write

LOGGER = logging.getLogger(__name__)
CKPT_PATTERN = re.compile(r"^checkpoint_epoch_(\d+)\.pth$")
LATEST_NAME = "latest_model.pth"  # OpenPCDet's mid-epoch checkpoint
NUMPY_SCALAR_KINDS = (np.float64, np.float32, np.float16, np.int64, np.int32, np.int16, np.int8,
                      np.uint64, np.uint32, np.uint16, np.uint8, np.bool_)


def checkpoint_name(epoch: int) -> str:
    return f"checkpoint_epoch_{epoch}.pth"


def save_checkpoint(path: PathLike, state: Dict[str, Any]) -> None:
    """Write ``state`` so that ``path`` is either absent, the old file or the complete new one."""
    with atomic_write(path, "wb") as handle:
        torch.save(state, handle)


def numpy_scalar_globals() -> List[Any]:
    """The numpy objects a weights-only read may build: scalars (``numpy...multiarray.scalar``)
    and the dtypes they name; for ``torch.serialization.safe_globals``."""
    core = getattr(np, "_core", None) or np.core  # numpy 2 / numpy 1
    dtypes = {type(np.dtype(kind)) for kind in NUMPY_SCALAR_KINDS}
    return [core.multiarray.scalar, np.dtype, *sorted(dtypes, key=lambda t: t.__name__)]


def _load_weights_only(path: Path, map_location: Any) -> Any:
    serialization = torch.serialization
    if not hasattr(serialization, "safe_globals"):  # torch < 2.5: tensors and builtins only
        return torch.load(path, map_location=map_location, weights_only=True)
    # only what is not allowed yet: leaving the context removes what it added, even globals a
    # caller allowed for the whole process (as the pcdet CPU runtime does)
    allowed = serialization.get_safe_globals()
    missing = [name for name in numpy_scalar_globals() if name not in allowed]
    with serialization.safe_globals(missing):
        return torch.load(path, map_location=map_location, weights_only=True)


def load_checkpoint(path: PathLike, map_location: Any = "cpu") -> Dict[str, Any]:
    """Read a checkpoint; a missing, foreign, corrupt or truncated file is an InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    try:
        state = _load_weights_only(path, map_location)
    except (RuntimeError, pickle.UnpicklingError, EOFError, ValueError, zipfile.BadZipFile,
            KeyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "numpy" in str(exc) and not hasattr(torch.serialization, "safe_globals"):
            raise InputError(f"{path}: holds numpy values (an OpenPCDet / ST3D optimiser state), "
                             f"which torch {torch.__version__} cannot read weights-only; "
                             "torch >= 2.5 can") from exc
        raise InputError(f"{path}: not a readable PyTorch checkpoint (corrupt or truncated?): "
                         f"{first}") from exc
    if not isinstance(state, dict):
        raise InputError(f"{path}: a checkpoint should hold a dict, got {type(state).__name__}")
    return state


def load_model_state(path: PathLike) -> Dict[str, torch.Tensor]:
    """The model weights of a training checkpoint, or of a file holding a plain state dict."""
    state = load_checkpoint(path)
    weights = state.get("model_state", state)
    if not isinstance(weights, dict) or not weights or not all(
            isinstance(value, torch.Tensor) for value in weights.values()):
        raise InputError(f"{path}: holds neither 'model_state' nor a plain model state dict")
    return weights


def list_checkpoints(folder: PathLike) -> List[Path]:
    """``checkpoint_epoch_N.pth`` files in ``folder``, oldest epoch first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := CKPT_PATTERN.match(p.name))]
    return [p for _, p in sorted(found)]


def prune_checkpoints(folder: PathLike, keep: int) -> None:
    """Keep the newest ``keep`` epoch checkpoints."""
    for path in list_checkpoints(folder)[:-keep] if keep > 0 else []:
        path.unlink(missing_ok=True)


def _readable(paths: List[Path]) -> Optional[Tuple[Path, Dict[str, Any]]]:
    """The first of ``paths`` that loads, skipping unreadable ones (with a warning)."""
    for path in paths:
        try:
            return path, load_checkpoint(path)
        except InputError as exc:
            LOGGER.warning("skipping %s", exc)
    return None


def resume_checkpoint(folder: PathLike) -> Optional[Tuple[Path, Dict[str, Any]]]:
    """(path, state) a run in ``folder`` continues from: the newest readable epoch checkpoint,
    or a readable ``latest_model.pth`` when it holds more iterations (on a tie the epoch
    checkpoint, which also holds the epoch's end-of-epoch work)."""
    latest = Path(folder) / LATEST_NAME
    found = [_readable(list(reversed(list_checkpoints(folder)))),
             _readable([latest] if latest.is_file() else [])]
    return max((f for f in found if f is not None), key=lambda f: int(f[1].get("it", -1)),
               default=None)


def rng_state() -> Dict[str, Any]:
    """Python, NumPy, torch (and CUDA) generator states as tensors and numbers."""
    version, py_state, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    state = {
        "python": torch.tensor(py_state, dtype=torch.int64),
        "python_version": version,
        "python_gauss": gauss,
        "numpy": torch.from_numpy(np_keys.astype(np.int64)),
        "numpy_name": np_name,
        "numpy_pos": int(np_pos),
        "numpy_has_gauss": int(np_has_gauss),
        "numpy_gauss": float(np_gauss),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict[str, Any]) -> None:
    """Restore what ``rng_state`` returned."""
    random.setstate((state["python_version"], tuple(state["python"].tolist()),
                     state["python_gauss"]))
    np.random.set_state((state["numpy_name"], state["numpy"].numpy().astype(np.uint32),
                         state["numpy_pos"], state["numpy_has_gauss"], state["numpy_gauss"]))
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
