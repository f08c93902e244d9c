"""BatchNorm folding for frozen networks (st3d_plugin.models.fold): the same function with the
norms merged into the layers before them, only where the order is certain."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from models_synthetic import one_torch_thread, synthetic_batch, tiny_config, tiny_dataset  # noqa: F401
from st3d_plugin.distill.mimic import MimicHook
from st3d_plugin.models.build import build_detector
from st3d_plugin.models.fold import fold_batchnorm


def _with_statistics(model: nn.Module, seed: int = 0) -> nn.Module:
    """Random affine parameters and running statistics, so a wrong fold shows."""
    gen = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and module.track_running_stats:
            channels = module.num_features
            module.weight.data = torch.rand(channels, generator=gen) + 0.5
            module.bias.data = torch.randn(channels, generator=gen) * 0.1
            module.running_mean = torch.randn(channels, generator=gen) * 0.2
            module.running_var = torch.rand(channels, generator=gen) + 0.5
    return model.eval()


def _count(model: nn.Module, kind: type) -> int:
    return sum(isinstance(m, kind) for m in model.modules())


def test_folded_pointpillars_computes_the_same_outputs(one_torch_thread):  # noqa: F811
    torch.manual_seed(0)
    model = _with_statistics(build_detector(tiny_config(iou_branch=True).MODEL, 1, tiny_dataset()))
    folded = copy.deepcopy(model)
    norms = _count(model, nn.modules.batchnorm._BatchNorm)
    assert fold_batchnorm(folded) == norms  # every norm of our detector follows its layer
    assert _count(folded, nn.modules.batchnorm._BatchNorm) == 0
    gt = np.array([[10.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1]], np.float32)
    batch = synthetic_batch([gt, gt], np.random.default_rng(0))
    with torch.inference_mode():
        want, got = model(dict(batch)), folded(dict(batch))
    for key in ("pillar_features", "spatial_features_2d", "batch_cls_preds", "batch_box_preds"):
        scale = want[key].abs().max().item()
        assert torch.allclose(got[key], want[key], rtol=1e-4, atol=1e-5 * scale), key
    assert fold_batchnorm(folded) == 0  # a second call finds nothing left


def test_only_norms_right_after_a_layer_are_folded():
    torch.manual_seed(0)
    model = _with_statistics(nn.Sequential(
        nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(),
        nn.ConvTranspose2d(4, 4, 2, stride=2, bias=False), nn.BatchNorm2d(4),
        nn.ReLU(), nn.BatchNorm2d(4),            # after a ReLU: not foldable
        nn.Conv2d(4, 2, 1), nn.BatchNorm2d(2, track_running_stats=False)))  # batch statistics
    x = torch.randn(2, 3, 6, 6)
    with torch.no_grad():
        want = model(x)
        assert fold_batchnorm(model) == 2
        got = model(x)
    kinds = [type(m).__name__ for m in model]
    assert kinds == ["Conv2d", "Identity", "ReLU", "ConvTranspose2d", "Identity", "ReLU",
                     "BatchNorm2d", "Conv2d", "BatchNorm2d"]
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-5)


def test_training_mode_is_refused():
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(nn.Sequential(nn.Conv2d(1, 1, 1), nn.BatchNorm2d(1)))


def test_the_mimic_hooks_teacher_is_folded_and_frozen(one_torch_thread):  # noqa: F811
    teacher = build_detector(tiny_config().MODEL, 1, tiny_dataset())
    hook = MimicHook(teacher, {})
    hook.prepare(torch.device("cpu"))
    assert _count(teacher, nn.modules.batchnorm._BatchNorm) == 0
    assert not teacher.training
    assert not any(p.requires_grad for p in teacher.parameters())  # the folded layers too
