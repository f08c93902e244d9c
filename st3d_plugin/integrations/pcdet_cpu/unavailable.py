"""Extension functions outside the PointPillars and SECOND-IoU paths: importable, so pcdet's
``models/__init__.py`` (which imports every detector) loads, but a call says plainly which
detector needs a GPU instead of failing somewhere inside pcdet."""
from __future__ import annotations

import types
from typing import Any, Callable

from st3d_plugin.errors import InputError

SUPPORTED = "PointPillar and SECONDNetIoU"


def unavailable(extension: str, function: str, used_by: str) -> Callable[..., Any]:
    """A stand-in for ``extension.function`` that refuses with a message naming its users."""

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise InputError(f"{extension}.{function} ({used_by}) has no CPU implementation in "
                         f"`st3d-ld patch --cpu`, which runs {SUPPORTED} without CUDA; run this "
                         "detector on a GPU with pcdet's compiled extensions")

    refuse.__name__ = function
    return refuse


def unavailable_module(name: str, used_by: str) -> types.ModuleType:
    """A module every attribute of which is an :func:`unavailable` function."""
    module = types.ModuleType(name, f"{name}: not on the CPU ({used_by}); see {__name__}")

    def __getattr__(function: str) -> Callable[..., Any]:
        if function.startswith("__"):
            raise AttributeError(function)
        return unavailable(name.rsplit(".", 1)[-1], function, used_by)

    module.__getattr__ = __getattr__  # type: ignore[attr-defined]
    return module
