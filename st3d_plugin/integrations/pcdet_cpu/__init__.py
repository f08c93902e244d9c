"""Run an ST3D / OpenPCDet checkout on a machine without CUDA (``st3d-ld patch ST3D_DIR --cpu``).

The patch adds one marked block to the checkout's ``pcdet/__init__.py`` that calls
:func:`install` when ``torch.cuda.is_available()`` is False, before any other pcdet module
loads. :func:`install` then:

- registers CPU modules under the names of pcdet's five compiled extensions
  (``pcdet.ops.iou3d_nms.iou3d_nms_cuda``, ...), so ``from . import iou3d_nms_cuda`` finds them:
  rotated IoU, NMS and points-in-boxes from :mod:`st3d_plugin.ops`; the functions of other
  detectors' extensions (PV-RCNN's and PointRCNN's point ops, Part-A2's pooling) refuse when
  called, naming the detector (:mod:`.unavailable`);
- makes pcdet's hard ``.cuda()`` calls and ``torch.cuda.FloatTensor(...)`` allocations stay on
  the CPU (tensors and modules are returned as they are), which is all they mean there;
- makes spconv 2's CPU build train: its ``get_current_stream`` asks CUDA for a stream even for
  CPU tensors; on the CPU the stream is 0 (spconv's own convention for "none");
- puts a CPU ``rotate_iou_gpu_eval`` (:mod:`.kitti_rotate_iou`) in the place of the
  ``numba.cuda`` kernel of ST3D's KITTI evaluation (numba's CUDA simulator runs the kernel too,
  but 40x slower than training); the rest of the evaluation is numba's CPU JIT, as on a GPU;
- allows numpy scalars in weights-only ``torch.load`` (torch >= 2.6 defaults to it), so ST3D
  reads its own checkpoints, whose adam_onecycle state holds numpy float64s
  (:func:`st3d_plugin.engine.checkpoint.numpy_scalar_globals`, nothing more);
- restores ``collections.Iterable`` (removed in Python 3.10), which ST3D's ``fastai_optim``
  imports, so ``tools/train.py`` starts on a current Python.

Voxelisation needs nothing: ST3D's ``VoxelGeneratorWrapper`` already uses spconv 2's
``Point2VoxelCPU3d`` when spconv 1.x's ``VoxelGenerator`` is absent, and sparse convolutions run
on spconv 2's real CPU kernels. Everything is idempotent and only ever applied without CUDA.
"""
from __future__ import annotations

import collections
import collections.abc
import importlib
import sys
from typing import Any

import torch

from st3d_plugin.engine.checkpoint import numpy_scalar_globals
from st3d_plugin.integrations.pcdet_cpu import iou3d_nms, kitti_rotate_iou, roiaware_pool3d
from st3d_plugin.integrations.pcdet_cpu.unavailable import unavailable_module

EXTENSIONS = {
    "pcdet.ops.iou3d_nms.iou3d_nms_cuda": iou3d_nms,
    "pcdet.ops.roiaware_pool3d.roiaware_pool3d_cuda": roiaware_pool3d,
    "pcdet.datasets.kitti.kitti_object_eval_python.rotate_iou": kitti_rotate_iou,
}
UNAVAILABLE_EXTENSIONS = {
    "pcdet.ops.roipoint_pool3d.roipoint_pool3d_cuda": "RoI point pooling (PointRCNN)",
    "pcdet.ops.pointnet2.pointnet2_stack.pointnet2_stack_cuda": "PointNet++ stack ops (PV-RCNN)",
    "pcdet.ops.pointnet2.pointnet2_batch.pointnet2_batch_cuda": "PointNet++ batch ops (PointRCNN)",
}
CUDA_TENSOR_TYPES = ("FloatTensor", "DoubleTensor", "HalfTensor", "LongTensor", "IntTensor",
                     "ShortTensor", "ByteTensor", "CharTensor", "BoolTensor")
SPCONV_REQUIREMENT = "spconv>=2 (CPU build: pip install spconv==2.3.8)"


def _tensor_stays(self: torch.Tensor, device: Any = None, non_blocking: bool = False,
                  **kwargs: Any) -> torch.Tensor:
    return self


def _module_stays(self: torch.nn.Module, device: Any = None) -> torch.nn.Module:
    return self


def _cpu_stream() -> int:
    return 0


def _keep_cuda_calls_on_cpu() -> None:
    torch.Tensor.cuda = _tensor_stays  # type: ignore[method-assign]
    torch.nn.Module.cuda = _module_stays  # type: ignore[method-assign]
    for name in CUDA_TENSOR_TYPES:
        setattr(torch.cuda, name, getattr(torch, name))


def _register_extensions() -> None:
    for name, module in EXTENSIONS.items():
        sys.modules[name] = module
    for name, used_by in UNAVAILABLE_EXTENSIONS.items():
        sys.modules[name] = unavailable_module(name, used_by)


def spconv_cpu_streams() -> None:
    """Point every spconv module's ``get_current_stream`` at the CPU's stream 0."""
    try:
        cppcore = importlib.import_module("spconv.pytorch.cppcore")
    except ImportError as exc:
        raise ImportError(f"pcdet imports spconv for its sparse backbones; install "
                          f"{SPCONV_REQUIREMENT} ({exc})") from exc
    importlib.import_module("spconv.pytorch")  # imports the modules that hold a copy
    original = cppcore.get_current_stream
    if original is _cpu_stream:
        return
    for name, module in list(sys.modules.items()):
        if name.startswith("spconv.") and getattr(module, "get_current_stream", None) is original:
            module.get_current_stream = _cpu_stream


def install() -> None:
    """Everything pcdet needs on a machine without CUDA; does nothing where CUDA is available."""
    if torch.cuda.is_available():
        return
    if hasattr(torch.serialization, "add_safe_globals"):
        torch.serialization.add_safe_globals(numpy_scalar_globals())
    if not hasattr(collections, "Iterable"):
        collections.Iterable = collections.abc.Iterable  # type: ignore[attr-defined]
    _keep_cuda_calls_on_cpu()
    _register_extensions()
    spconv_cpu_streams()
