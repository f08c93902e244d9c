"""The default sim model on the data layer's real batches (simulated KITTI-layout frames)."""
from __future__ import annotations

import pytest
import torch

from models_synthetic import CONFIG, one_torch_thread  # noqa: F401 (fixture)
from st3d_plugin.config import load_config
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.models.build import build_detector
from st3d_plugin.sim.dataset import generate

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_default_model_trains_on_collated_sim_frames(tmp_path):
    generate(tmp_path, "kitti_hdl64e", {"train": [0, 1]}, seed=0, progress=False)
    cfg = load_config(CONFIG)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 2, True, 0, seed=0,
                                          root_path=tmp_path, split="train")
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    batch = next(iter(loader))
    out = model(batch)
    assert out["spatial_features_2d"].shape == (2, 192, 80, 80)
    assert out["batch_cls_preds"].shape == (2, 80 * 80 * 2, 1)
    losses = model.losses(out)
    assert set(losses) == {"loss_cls", "loss_box", "loss_dir"}
    assert losses["loss_box"] > 0  # the simulated cars gave positive anchors
    sum(losses.values()).backward()
    model.eval()
    with torch.no_grad():
        out = model(batch)
        preds = model.post_process(out)
    assert out["batch_box_preds"].shape == (2, 80 * 80 * 2, 7)
    assert len(preds) == 2 and all(p["pred_boxes"].shape[1] == 7 for p in preds)
