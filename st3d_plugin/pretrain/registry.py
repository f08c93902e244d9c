"""Registry of source-pretraining methods, reached by name (``st3d-ld train --pretrain NAME``).

A method is a function of one :class:`PretrainJob` that trains under ``job.output_dir`` and
returns a :class:`PretrainResult` naming the checkpoint it hands to adaptation. Third-party
methods register themselves with the same decorator the built-ins use::

    from st3d_plugin.pretrain import PretrainJob, PretrainResult, register_pretrain

    @register_pretrain("my_method")
    def my_method(job: PretrainJob) -> PretrainResult: ...

From the command line, ``--pretrain package.module:NAME`` imports ``package.module`` first, so
its registration runs. Unknown and duplicate names are InputErrors that list the known names.
"""
from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Mapping, Optional

from st3d_plugin.errors import InputError

if TYPE_CHECKING:
    from st3d_plugin.engine.options import TrainOptions

NAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


@dataclass(frozen=True)
class PretrainJob:
    """What ``st3d-ld train`` hands a method: the resolved config and the run's settings."""

    cfg: Mapping[str, Any]
    output_dir: Path
    options: "TrainOptions"  # process context, batch size, workers, seed, checkpoints, progress
    epochs: Optional[int] = None  # None: the config's
    init_ckpt: Optional[str] = None
    stage_ckpt: Optional[int] = None  # multi-stage methods: the epoch each stage hands on


@dataclass(frozen=True)
class PretrainResult:
    checkpoint: Path  # the pretrained model, for evaluation or self-training
    message: str  # one line for the user


PretrainFn = Callable[[PretrainJob], PretrainResult]
_METHODS: Dict[str, PretrainFn] = {}


def register_pretrain(name: str) -> Callable[[PretrainFn], PretrainFn]:
    """Decorator: register ``fn`` as pretraining method ``name``."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise InputError(f"pretraining method name {name!r} should be an identifier such as "
                         "'my_method'")

    def decorate(fn: PretrainFn) -> PretrainFn:
        if name in _METHODS:
            owner = _METHODS[name]
            raise InputError(f"pretraining method {name!r} is already registered (by "
                             f"{owner.__module__}.{owner.__qualname__}); known: "
                             f"{available_methods()}")
        _METHODS[name] = fn
        return fn

    return decorate


def available_methods() -> List[str]:
    return sorted(_METHODS)


def get_method(name: str) -> PretrainFn:
    """The method registered as ``name``; ``module:NAME`` imports ``module`` first."""
    if ":" in name:
        module, _, name = name.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise InputError(f"--pretrain {module}:{name}: cannot import {module!r} ({exc})"
                             ) from exc
    if name not in _METHODS:
        raise InputError(f"unknown pretraining method {name!r}; known: {available_methods()}")
    return _METHODS[name]
