"""BatchNorm folded into the layer before it, for a frozen network such as the distillation
teacher.

In eval mode a BatchNorm is a fixed per-channel affine map, so it can be merged into the weights
and bias of the convolution or linear layer that feeds it: the network computes the same function
(up to float rounding, about 1e-6 relative) with one pass over each feature map fewer. The
teacher's forward pass is most of what distillation adds to a training step, and its BatchNorms
are about a tenth of that pass on a CPU (docs/distillation.md, "Cost").

Only pairs whose order is certain are folded: a BatchNorm right after a convolution or linear
layer inside an ``nn.Sequential``, and the linear + norm of our pillar feature net's layers.
Everything else (OpenPCDet's own modules, BatchNorms after a ReLU) is left as it is.
"""
from __future__ import annotations

from typing import Optional

from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from st3d_plugin.models.vfe import PFNLayer

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
_TRANSPOSED = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)


def _foldable(norm: nn.Module) -> bool:
    return isinstance(norm, _BatchNorm) and norm.running_mean is not None


def _fused(layer: nn.Module, norm: nn.Module) -> Optional[nn.Module]:
    """``layer`` followed by ``norm`` as one layer, or None when they cannot be merged."""
    if not _foldable(norm):
        return None
    if isinstance(layer, _CONVS):
        return fuse_conv_bn_eval(layer, norm)
    if isinstance(layer, _TRANSPOSED):
        return fuse_conv_bn_eval(layer, norm, transpose=True)
    if isinstance(layer, nn.Linear):
        return fuse_linear_bn_eval(layer, norm)
    return None


def fold_batchnorm(model: nn.Module) -> int:
    """Fold, in place, every BatchNorm of the eval-mode ``model`` that directly follows a
    convolution or linear layer in an ``nn.Sequential`` (and each ``PFNLayer``'s norm) into that
    layer, the BatchNorm becoming ``nn.Identity``; returns how many were folded. For frozen
    networks only: the folded layers no longer train as the original ones would."""
    if model.training:
        raise ValueError("fold_batchnorm needs a model in eval mode (BatchNorm's running "
                         "statistics are what gets folded)")
    folded = 0
    for module in list(model.modules()):
        if isinstance(module, nn.Sequential):
            for i in range(len(module) - 1):
                fused = _fused(module[i], module[i + 1])
                if fused is not None:
                    module[i], module[i + 1] = fused, nn.Identity()
                    folded += 1
        elif isinstance(module, PFNLayer):
            fused = _fused(module.linear, module.norm)
            if fused is not None:
                module.linear, module.norm = fused, nn.Identity()
                folded += 1
    return folded
