"""MimicHook end to end with the reference PointPillars and the engine's Trainer.

The hand-made-tensor tests in test_distill_mimic.py pin the hook's arithmetic. This file checks
the same promises hold for the real detector: zero loss for self-distillation, and a saved
student that is exactly a plain PointPillars after training with the light ROI head.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from models_synthetic import synthetic_batch, tiny_config, tiny_dataset
from st3d_plugin.distill.mimic import MimicHook
from st3d_plugin.distill.roi_sampler import select_proposals
from st3d_plugin.engine.checkpoint import load_checkpoint
from st3d_plugin.engine.optimization import IterationSchedule
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.models.build import build_detector
from st3d_plugin.models.detector import count_parameters
from st3d_plugin.models.fold import fold_batchnorm

INPUT_KEYS = ("points", "voxels", "voxel_coords", "voxel_num_points", "batch_size", "gt_boxes")
FAST = {"NMS_PRE_MAXSIZE": 300, "NMS_POST_MAXSIZE": 64, "ROI_PER_IMAGE": 32}


def detector() -> torch.nn.Module:
    return build_detector(tiny_config().MODEL, 1, tiny_dataset())


def paired_batch(seed: int, teacher_seed: int) -> dict:
    frames = [np.array([[8.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.4, 1.0],
                        [16.0, -5.0, -0.9, 3.9, 1.6, 1.56, -1.2, 1.0]], np.float32),
              np.array([[12.0, 6.0, -0.9, 3.9, 1.6, 1.56, 2.0, 1.0]], np.float32)]
    student = synthetic_batch(frames, np.random.default_rng(seed))
    teacher = synthetic_batch(frames, np.random.default_rng(teacher_seed))
    student["teacher"] = {key: teacher[key] for key in INPUT_KEYS}
    return student


@pytest.fixture(autouse=True)
def seeded():
    torch.manual_seed(0)


def test_self_distillation_of_pointpillars_is_zero():
    student = detector()
    hook = MimicHook(copy.deepcopy(student), FAST)  # geometry comes from the batch
    hook.prepare(torch.device("cpu"))
    student.eval()  # batch norm in eval on both sides: the same network on the same scan
    batch = student(paired_batch(1, 1))
    same = hook.losses(batch)["loss_mimic"].item()
    other = student(paired_batch(1, 2))
    different = hook.losses(other)["loss_mimic"].item()
    # the teacher's BatchNorms are folded into its convolutions: the same function up to float
    # rounding, so the distance to itself is rounding, far below that to another scan
    assert 0 <= same < 1e-4 * different, (same, different)


def test_trained_student_is_a_plain_pointpillars(tmp_path):
    plain = detector()
    student = copy.deepcopy(plain)
    hook = MimicHook(detector(), {**FAST, "ROI_HEAD": {"ENABLED": True, "FC_CHANNELS": [32]}})
    optimizer = torch.optim.Adam(student.parameters(), lr=1e-3)
    schedule = IterationSchedule(optimizer, lambda step: (1e-3, None))
    loader = [paired_batch(10 + i, 20 + i) for i in range(2)]
    trainer = Trainer(student, optimizer, schedule, loader, 1, ckpt_dir=tmp_path / "ckpt",
                      hooks=[hook], progress=False)
    trainer.train()
    assert {"loss_mimic", "loss_roi_cls", "loss_roi_reg", "loss_cls"} <= set(trainer.last_losses)
    assert hook.roi_head_ is not None

    saved = load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_1.pth")
    assert set(saved["hooks"]["0:MimicHook"]) == {"roi_head", "channels"}
    weights = saved["model_state"]
    assert {k: v.shape for k, v in weights.items()} == {k: v.shape for k, v in
                                                        plain.state_dict().items()}
    assert [type(m) for m in student.modules()] == [type(m) for m in plain.modules()]
    assert count_parameters(student) == count_parameters(plain)

    fresh = detector()
    fresh.load_state_dict(weights, strict=True)
    probe = paired_batch(99, 99)
    del probe["teacher"]
    with torch.no_grad():
        ours, theirs = student.eval()(dict(probe)), fresh.eval()(dict(probe))
    for key in ("spatial_features_2d", "batch_box_preds", "batch_cls_preds"):
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=0)


def test_overlapped_step_equals_the_serial_step(tmp_path):
    """The Trainer's distillation step (the teacher's side on the hook's worker thread: for the
    first step its NMS and matching during the student's forward pass, for the others the
    teacher's forward pass too, during the step before) trains PointPillars to the same
    weights, bit for bit, as the same steps with everything in losses, at the paper's NMS
    settings."""
    start, teacher = detector(), detector()

    def train(overlapped: bool) -> torch.nn.Module:
        torch.manual_seed(3)
        student = copy.deepcopy(start)
        hook = MimicHook(copy.deepcopy(teacher), {"ROI_PER_IMAGE": 32})
        if not overlapped:
            hook.before_step = lambda batch: None
            hook.prefetch = lambda batch: None
        optimizer = torch.optim.Adam(student.parameters(), lr=1e-3)
        schedule = IterationSchedule(optimizer, lambda step: (1e-3, None))
        loader = [paired_batch(30 + i, 40 + i) for i in range(3)]
        Trainer(student, optimizer, schedule, loader, 1, ckpt_dir=tmp_path / str(overlapped),
                hooks=[hook], progress=False, precise_bn_batches=0).train()
        return student

    serial, overlapped = train(False), train(True)
    for (name, a), b in zip(overlapped.state_dict().items(), serial.state_dict().values()):
        assert torch.equal(a, b), name


def test_prepared_teacher_proposals_equal_those_of_the_eager_decoding():
    """prepare() makes the teacher's head decode on demand; the proposals its NMS selects from
    those boxes are the ones of the fully decoded batch, at the paper's NMS settings."""
    teacher = detector()
    eager_teacher = copy.deepcopy(teacher)
    hook = MimicHook(teacher, {})
    hook.prepare(torch.device("cpu"))
    assert teacher.dense_head.decode_in_eval is False
    batch = paired_batch(5, 6)["teacher"]
    with torch.no_grad():
        lazy = teacher(dict(batch))
        eager_teacher.eval()
        fold_batchnorm(eager_teacher)
        eager = eager_teacher(dict(batch))
    assert "batch_box_preds" not in lazy
    torch.testing.assert_close(lazy["batch_cls_preds"], eager["batch_cls_preds"], rtol=0, atol=0)
    settings = (9000, 512, 0.8)
    ours = select_proposals(teacher.dense_head.frame_boxes(lazy), lazy["batch_cls_preds"],
                            *settings)
    theirs = select_proposals(eager["batch_box_preds"], eager["batch_cls_preds"], *settings)
    assert ours.valid.sum() > 0
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
