"""MimicHook and the light ROI head on a tiny hand-made detector that emits OpenPCDet batch dicts.

The detector is built here (not st3d_plugin.models) so the hook is tested only against the
batch-dict contract: spatial_features_2d, batch_box_preds, batch_cls_preds.
"""
from __future__ import annotations

import copy
import math
import threading
from pathlib import Path
from typing import Optional

import pytest
import torch
from torch import nn

from engine_toys import SGD_CFG, CountingHook, LrHook, with_step_clock
from st3d_plugin.distill.mimic import MimicHook, bev_geometry, resolve_distill_config
from st3d_plugin.engine.checkpoint import LATEST_NAME, load_checkpoint
from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
from st3d_plugin.engine.trainer import Trainer
from st3d_plugin.errors import InputError

PC_RANGE = [0.0, -8.0, -3.0, 16.0, 8.0, 1.0]
VOXEL = [0.5, 0.5, 4.0]  # a 32 x 32 grid; the toy's map has stride 2: 16 x 16 cells of 1 m
CAR = [3.9, 1.6, 1.56]


class ToyDetector(nn.Module):
    """Occupancy BEV -> conv (stride 2) -> one anchor per cell, boxes = anchor + small offsets."""

    def __init__(self, num_class: int = 2) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(1, 8, 3, stride=2, padding=1), nn.ReLU(),
                                      nn.Conv2d(8, 8, 3, padding=1))
        self.cls_head = nn.Conv2d(8, num_class, 1)
        self.box_head = nn.Conv2d(8, 2, 1)

    def forward(self, batch: dict) -> dict:
        points = batch["points"]
        frame = points[:, 0].long()
        ix = ((points[:, 1] - PC_RANGE[0]) / VOXEL[0]).long().clamp(0, 31)
        iy = ((points[:, 2] - PC_RANGE[1]) / VOXEL[1]).long().clamp(0, 31)
        bev = points.new_zeros(batch["batch_size"], 1, 32, 32)
        bev.index_put_((frame, torch.zeros_like(frame), iy, ix), torch.ones_like(points[:, 0]),
                       accumulate=True)
        features = self.backbone(bev)
        batch["spatial_features_2d"] = features
        batch["spatial_features_2d_stride"] = 2
        size = batch["batch_size"]
        centre_x = torch.arange(16, dtype=points.dtype) + 0.5
        centre_y = torch.arange(16, dtype=points.dtype) - 7.5
        grid_y, grid_x = torch.meshgrid(centre_y, centre_x, indexing="ij")
        offsets = 0.1 * torch.tanh(self.box_head(features))                 # (B, 2, 16, 16)
        boxes = torch.stack([grid_x + offsets[:, 0], grid_y + offsets[:, 1]], dim=-1)
        boxes = boxes.reshape(size, -1, 2)
        rest = boxes.new_tensor([-1.0, *CAR, 0.0]).expand(size, boxes.shape[1], 5)
        batch["batch_box_preds"] = torch.cat([boxes, rest], dim=-1)
        batch["batch_cls_preds"] = self.cls_head(features).flatten(2).transpose(1, 2)
        batch["cls_preds_normalized"] = False
        return batch


def scan(seed: int, batch_size: int = 2, count: int = 400) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    xyz = torch.rand(batch_size * count, 3, generator=gen) * torch.tensor([16.0, 16.0, 2.0])
    xyz = xyz + torch.tensor([0.0, -8.0, -2.0])
    frame = torch.arange(batch_size).repeat_interleave(count).to(xyz.dtype)[:, None]
    return torch.cat([frame, xyz], dim=1)


def make_batch(student_seed: int = 1, teacher_seed: int = 1) -> dict:
    gt = torch.zeros(2, 3, 8)
    gt[0, 0] = torch.tensor([4.5, 0.5, -1.0, *CAR, 0.0, 1.0])
    gt[0, 1] = torch.tensor([10.5, -3.5, -1.0, *CAR, 0.3, 2.0])
    gt[1, 0] = torch.tensor([8.5, 4.5, -1.0, *CAR, 0.0, 1.0])
    gt[1, 1] = torch.tensor([12.5, -6.5, -1.0, *CAR, 0.0, -1.0])  # an ignore region
    return {"points": scan(student_seed), "batch_size": 2, "gt_boxes": gt,
            "teacher": {"points": scan(teacher_seed), "batch_size": 2, "gt_boxes": gt.clone()}}


def hook_for(teacher: nn.Module, **cfg) -> MimicHook:
    hook = MimicHook(teacher, {"ROI_PER_IMAGE": 16, **cfg}, point_cloud_range=PC_RANGE,
                     voxel_size=VOXEL)
    hook.prepare(torch.device("cpu"))
    return hook


@pytest.fixture(autouse=True)
def seeded():
    torch.manual_seed(0)


@pytest.mark.parametrize("region", ["roi", "gt", "all"])
def test_same_network_same_input_gives_zero_loss(region):
    student = ToyDetector()
    hook = hook_for(copy.deepcopy(student), MIMIC_REGION=region)
    batch = student(make_batch())
    loss = hook.losses(batch)["loss_mimic"]
    assert loss.item() == 0.0
    loss.backward()  # the L2 norm at zero distance must not produce NaN gradients
    assert all(torch.isfinite(p.grad).all() for p in student.parameters() if p.grad is not None)


@pytest.mark.parametrize("region", ["roi", "gt", "all"])
def test_gradients_reach_the_student_only(region):
    student, teacher = ToyDetector(), ToyDetector()
    hook = hook_for(teacher, MIMIC_REGION=region)
    batch = student(make_batch(student_seed=1, teacher_seed=2))
    loss = hook.losses(batch)["loss_mimic"]
    assert loss.item() > 0
    loss.backward()
    assert not teacher.training
    assert all(not p.requires_grad and p.grad is None for p in teacher.parameters())
    assert student.backbone[0].weight.grad.abs().sum() > 0


def test_loss_is_the_weighted_mean_l2_distance():
    """'all': the mean over pixels of ||f_t - f_s||_2; a constant offset of 0.5 in 4 channels
    gives 1.0 everywhere, times LOSS_WEIGHT."""
    class Constant(nn.Module):
        def __init__(self, value: float) -> None:
            super().__init__()
            self.value = value

        def forward(self, batch: dict) -> dict:
            batch["spatial_features_2d"] = torch.full((2, 4, 16, 16), self.value)
            batch["batch_box_preds"] = torch.zeros(2, 1, 7)
            batch["batch_cls_preds"] = torch.zeros(2, 1, 1)
            return batch

    batch = Constant(1.0)(make_batch())
    for region in ("all", "gt"):
        hook = hook_for(Constant(1.5), MIMIC_REGION=region, LOSS_WEIGHT=2.0)
        assert hook.losses(batch)["loss_mimic"].item() == pytest.approx(2.0)


def test_roi_region_uses_the_teachers_proposals():
    """Teacher and student see the same scan but differ in weights: L_m > 0 over 16 ROIs per
    frame. Anchors sit 1 m apart, so a car aligned with them has 3 proposals with IoU >= 0.55
    (its own anchor, IoU ~1, and those 1 m ahead and behind, IoU 2.9 / 4.9); the car turned by
    0.3 rad has one (its own anchor, IoU 0.70) and the ignore region none. Background fills
    the remaining slots."""
    student, teacher = ToyDetector(), ToyDetector()
    hook = hook_for(teacher, SAMPLE_ROI_BY_EACH_CLASS=False)
    batch = make_batch()
    samples = hook._draw(hook._match(teacher(batch["teacher"]), batch["gt_boxes"]))
    assert samples.rois.shape == (2, 16, 7) and samples.valid.all()
    positive = samples.ious >= 0.55
    assert positive.sum(dim=1).tolist() == [4, 3]
    assert positive[0, :4].all() and positive[1, :3].all()  # foreground first
    assert sorted(samples.gt_of_rois[0, :4, 7].tolist()) == [1.0, 1.0, 1.0, 2.0]
    assert hook.losses(student(batch))["loss_mimic"].item() > 0


def test_bad_config_and_batches_are_rejected():
    with pytest.raises(InputError, match="MIMIC_REGION='box' should be one of"):
        resolve_distill_config({"MIMIC_REGION": "box"})
    with pytest.raises(InputError, match="unknown keys \\['ROI_PER_IMAGES'\\]"):
        resolve_distill_config({"ROI_PER_IMAGES": 64})
    with pytest.raises(InputError, match="ROI_HEAD.FC_CHANNELS"):
        resolve_distill_config({"ROI_HEAD": {"FC_CHANNELS": [0]}})
    with pytest.raises(InputError, match="DISTILL.ROI_HEAD='on' should be a mapping"):
        resolve_distill_config({"ROI_HEAD": "on"})
    with pytest.raises(InputError, match="ROI_HEAD: unknown key 'LR' \\(removed\\): the ROI "
                                         "head trains in the detector's optimiser"):
        resolve_distill_config({"ROI_HEAD": {"ENABLED": True, "LR": 0.001}})
    with pytest.raises(InputError, match="CLS_BG_THRESH_LO=0.6 should be <= "):
        resolve_distill_config({"CLS_BG_THRESH_LO": 0.6})
    defaults = resolve_distill_config(None)
    assert (defaults.NMS_PRE_MAXSIZE, defaults.NMS_POST_MAXSIZE, defaults.NMS_THRESH,
            defaults.ROI_PER_IMAGE, defaults.FG_RATIO, defaults.REG_FG_THRESH,
            defaults.LOSS_WEIGHT, defaults.MIMIC_REGION) == (9000, 512, 0.8, 128, 0.5, 0.55,
                                                             1.0, "roi")
    student = ToyDetector()
    hook = hook_for(ToyDetector())
    batch = student(make_batch())
    del batch["teacher"]
    with pytest.raises(InputError, match="no 'teacher' entry"):
        hook.losses(batch)
    with pytest.raises(RuntimeError, match="prepare"):
        MimicHook(student, {}, point_cloud_range=PC_RANGE, voxel_size=VOXEL).losses(batch)


def test_geometry_from_arguments_or_batch():
    features = torch.zeros(1, 4, 16, 16)
    recorded = {"spatial_features_2d": features, "point_cloud_range": torch.tensor(PC_RANGE),
                "voxel_size": torch.tensor(VOXEL), "spatial_features_2d_stride": 2}
    assert bev_geometry(recorded) == (PC_RANGE, VOXEL, (2.0, 2.0))
    # an OpenPCDet detector records neither: range from the arguments, stride 32 / 16 cells
    bare = {"spatial_features_2d": features}
    assert bev_geometry(bare, PC_RANGE, VOXEL) == (PC_RANGE, VOXEL, (2.0, 2.0))
    with pytest.raises(InputError, match="pass point_cloud_range and voxel_size"):
        bev_geometry(bare)
    with pytest.raises(InputError, match="should have 6 values"):
        bev_geometry(bare, PC_RANGE[:4], VOXEL)


class ToyStudent(ToyDetector):
    """The toy detector with a detection loss of its own, as the trainer needs."""

    def losses(self, batch: dict) -> dict:
        return {"loss_cls": batch["batch_cls_preds"].pow(2).mean()}


class NumpyGtStudent(ToyStudent):
    """A student fed as pcdet's models are: gt_boxes arrive as numpy and become a tensor in
    forward (load_data_to_gpu), after the hooks' before_step."""

    def forward(self, batch: dict) -> dict:
        batch["gt_boxes"] = torch.from_numpy(batch["gt_boxes"]).float()
        return super().forward(batch)


def mimic_trainer(student: nn.Module, hooks: list, epochs: int, steps: int,
                  ckpt_dir: Optional[Path] = None, cfg: dict = SGD_CFG, **kwargs) -> Trainer:
    """The engine's Trainer on ``steps`` paired toy batches per epoch (gt_boxes as numpy for
    a NumpyGtStudent)."""
    optimizer = build_optimizer(student, cfg)
    scheduler = build_scheduler(optimizer, steps, epochs, cfg)
    batches = [make_batch(student_seed=i, teacher_seed=i + 100) for i in range(steps)]
    if isinstance(student, NumpyGtStudent):
        batches = [{**batch, "gt_boxes": batch["gt_boxes"].numpy()} for batch in batches]
    return Trainer(student, optimizer, scheduler, batches, epochs, ckpt_dir=ckpt_dir,
                   hooks=hooks, progress=False, precise_bn_batches=0, **kwargs)


ROI_ON = {"ENABLED": True, "FC_CHANNELS": [32]}


def test_light_roi_head_trains_and_leaves_a_plain_student():
    torch.manual_seed(3)
    plain = ToyStudent()
    student = copy.deepcopy(plain)
    hook = hook_for(ToyDetector(), ROI_HEAD=ROI_ON)
    trainer = mimic_trainer(student, [hook], 1, 3)
    trainer.train()
    losses = trainer.last_losses
    assert {"loss_mimic", "loss_roi_cls", "loss_roi_reg"} <= set(losses)
    assert all(math.isfinite(v) for v in losses.values()) and losses["loss_roi_reg"] > 0

    # the head trained, and it lives in the hook, not in the student
    head_params = {id(p) for p in hook.roi_head_.parameters()}
    assert head_params.isdisjoint(id(p) for p in student.parameters())

    # same parameter names and shapes, same modules: the inference cost of a plain detector
    saved = student.state_dict()
    assert {k: v.shape for k, v in saved.items()} == {k: v.shape for k, v in
                                                      plain.state_dict().items()}
    assert [type(m) for m in student.modules()] == [type(m) for m in plain.modules()]
    reloaded = ToyDetector()
    reloaded.load_state_dict(saved, strict=True)
    probe = make_batch(student_seed=7)
    with torch.no_grad():
        a, b = student.eval()(dict(probe)), reloaded.eval()(dict(probe))
    for key in ("spatial_features_2d", "batch_box_preds", "batch_cls_preds"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert not torch.equal(saved["backbone.0.weight"], plain.state_dict()["backbone.0.weight"])


def test_roi_head_trains_on_the_loops_optimiser_and_schedule():
    """The head's parameters are a param group of the trainer's optimiser; its lr follows the
    schedule (halved after epoch 1)."""
    torch.manual_seed(4)
    hook, lrs = hook_for(ToyDetector(), ROI_HEAD=ROI_ON), LrHook()
    trainer = mimic_trainer(ToyStudent(), [hook, lrs], 2, 2)
    trainer.train()
    assert trainer.optimizer.param_groups[1]["params"] == list(hook.roi_head_.parameters())
    assert lrs.lrs == [[0.05, 0.05], [0.05, 0.05], [0.025, 0.025], [0.025, 0.025]]


def test_roi_head_gradients_are_clipped_with_the_students():
    """One step with a huge loss_mimic under GRAD_NORM_CLIP 0.1, and the same step unclipped:
    the joint norm of student and head gradients is 0.1, and the head's gradient (from its own
    losses, which loss_mimic does not touch) is scaled by the joint clip factor 0.1 / norm."""
    def one_step(clip: Optional[float]) -> Trainer:
        torch.manual_seed(4)
        hook = hook_for(ToyDetector(), LOSS_WEIGHT=1e4, ROI_HEAD=ROI_ON)
        trainer = mimic_trainer(ToyStudent(), [hook], 1, 1, grad_norm_clip=clip)
        trainer.train()
        return trainer

    clipped, free = one_step(0.1), one_step(None)
    norm = clipped.last_losses["grad_norm"]  # before clipping: loss_mimic dominates
    assert norm > 10.0
    grads = [p.grad for group in clipped.optimizer.param_groups for p in group["params"]
             if p.grad is not None]
    joint = torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))
    assert float(joint) == pytest.approx(0.1, rel=1e-4)
    for ours, theirs in zip(clipped.hooks[0].roi_head_.parameters(),
                            free.hooks[0].roi_head_.parameters()):
        torch.testing.assert_close(ours.grad, theirs.grad * (0.1 / norm), rtol=1e-4, atol=1e-12)


def test_roi_head_resumes_mid_run_exactly(tmp_path):
    """Killed at iteration 5 (2 batches into epoch 2) after the latest_model of iteration 4,
    resumed in a new 'process': the same student and ROI head weights, bit for bit, as an
    uninterrupted run, because the head's optimiser state is in the trainer's checkpoint."""
    torch.manual_seed(5)
    teacher, start = ToyDetector(), ToyStudent()

    def run(ckpt_dir: Path, kill_at: int = -1) -> Trainer:
        hook = hook_for(copy.deepcopy(teacher), ROI_HEAD=ROI_ON)
        return with_step_clock(mimic_trainer, copy.deepcopy(start),
                               [hook, CountingHook(kill_at)], 2, 3, ckpt_dir,
                               cfg={**SGD_CFG, "OPTIMIZER": "adam"}, grad_norm_clip=10.0,
                               ckpt_save_interval_minutes=1)

    torch.manual_seed(6)
    full = run(tmp_path / "full")
    full.train()
    torch.manual_seed(6)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "killed", kill_at=5).train()
    latest = load_checkpoint(tmp_path / "killed" / LATEST_NAME)
    assert (latest["it"], latest["epoch_batches"]) == (4, 1)
    assert set(latest["hooks"]["0:MimicHook"]) == {"roi_head", "channels"}
    assert len(latest["optimizer_state"]["param_groups"]) == 2  # student, ROI head

    torch.manual_seed(7)
    resumed = run(tmp_path / "killed")
    resumed.train()
    assert resumed.iteration == full.iteration == 6
    for ours, theirs in ((resumed.model, full.model),
                         (resumed.hooks[0].roi_head_, full.hooks[0].roi_head_)):
        for (name, a), b in zip(ours.state_dict().items(), theirs.state_dict().values()):
            assert torch.equal(a, b), name


@pytest.mark.parametrize("student_type, region, roi_head", [
    (ToyStudent, "roi", True), (NumpyGtStudent, "roi", True), (ToyStudent, "roi", False),
    (ToyStudent, "gt", False), (ToyStudent, "all", False), (ToyStudent, "all", True)])
def test_overlapped_teacher_side_equals_the_serial_step(student_type, region, roi_head):
    """In the Trainer the teacher's side of a step runs on a worker thread: for an epoch's
    first step the teacher's forward pass in before_step and its NMS and matching on the
    worker during the student's forward pass, for every later step all of it on the worker
    during the step before (prefetch). Without before_step and prefetch (a hook driven by
    hand) everything runs in losses, and with before_step alone the matching only is
    overlapped. All three give the same weights bit for bit, and the same state of torch's
    generator after the steps' random draws: with ROIs, with numpy gt_boxes (a pcdet batch),
    and for the regions that need no matching (gt, all) unless the ROI head samples."""
    where = {"forward": [], "match": []}
    extra = {"ROI_HEAD": ROI_ON} if roi_head else {}
    matches = 3 if region == "roi" or roi_head else 0

    def run(mode: str) -> Trainer:
        torch.manual_seed(8)
        hook = hook_for(ToyDetector(), MIMIC_REGION=region, **extra)
        for name, attr in (("forward", "_teacher_forward"), ("match", "_match")):
            def recorded(*args, _name=name, _function=getattr(hook, attr)):
                where[_name].append(threading.current_thread().name)
                return _function(*args)
            setattr(hook, attr, recorded)
        if mode == "serial":
            hook.before_step = lambda batch: None
        if mode != "prefetch":
            hook.prefetch = lambda batch: None
        trainer = mimic_trainer(student_type(), [hook], 1, 3)
        trainer.train()
        trainer.generator_state = torch.get_rng_state()
        assert trainer.hooks[0]._worker is None  # after_train shut the worker down
        return trainer

    main = threading.current_thread().name
    serial = run("serial")
    assert set(where["forward"] + where["match"]) == {main}
    assert len(where["match"]) == matches
    for mode, teacher_on_worker in (("before_step", 0), ("prefetch", 2)):
        where = {"forward": [], "match": []}
        trainer = run(mode)
        assert len(where["match"]) == matches
        assert all(name.startswith("mimic-teacher") for name in where["match"])
        assert sum(name != main for name in where["forward"]) == teacher_on_worker
        assert torch.equal(serial.generator_state, trainer.generator_state)
        modules = [(trainer.model, serial.model)]
        if roi_head:
            modules.append((trainer.hooks[0].roi_head_, serial.hooks[0].roi_head_))
        for ours, theirs in modules:
            for (name, a), b in zip(ours.state_dict().items(), theirs.state_dict().values()):
                assert torch.equal(a, b), (mode, name)


def test_a_prefetch_for_another_batch_is_dropped():
    """A loop that prefetches one batch and steps another: the prefetched side is waited for
    and dropped, the step computes its own, and the loss is that of losses alone."""
    torch.manual_seed(3)
    student, hook = ToyStudent(), hook_for(ToyDetector())
    batch, other = make_batch(teacher_seed=1), make_batch(teacher_seed=2)
    torch.manual_seed(4)
    expected = hook.losses(student(dict(batch)))["loss_mimic"]
    hook.prefetch(other)
    hook.before_step(batch)
    torch.manual_seed(4)
    assert torch.equal(hook.losses(student(batch))["loss_mimic"], expected)
    hook.prefetch(other)
    hook.after_train()  # waits for the prefetch no step used
    assert hook._worker is None and hook._ahead is None


def test_matching_errors_surface_in_the_step():
    """An error on the worker thread is raised by the step that needed it."""
    torch.manual_seed(9)
    hook = hook_for(ToyDetector())

    def broken(*args):
        raise InputError("broken matching")

    hook._match = broken
    with pytest.raises(InputError, match="broken matching"):
        mimic_trainer(ToyStudent(), [hook], 1, 2).train()



def test_third_party_loop_with_before_step_equals_losses_alone():
    """docs/distillation.md's loop outside the engine (no Trainer bound): before_step, the
    student's forward, losses, after_train; the same losses and gradients as losses alone."""

    def run(with_before_step: bool):
        torch.manual_seed(4)
        student, hook = ToyStudent(), hook_for(ToyDetector())
        grads = []
        for seed in range(3):
            batch = make_batch(student_seed=seed, teacher_seed=seed + 100)
            if with_before_step:
                hook.before_step(batch)
            loss = hook.losses(student(batch))["loss_mimic"]
            student.zero_grad()
            loss.backward()
            grads.append((loss.detach(), student.backbone[0].weight.grad.clone()))
        hook.after_train()
        assert hook._worker is None
        return grads

    for (loss_a, grad_a), (loss_b, grad_b) in zip(run(True), run(False)):
        assert torch.equal(loss_a, loss_b) and torch.equal(grad_a, grad_b)

def test_roi_head_loss_reaches_the_student_features():
    student = ToyDetector()
    hook = hook_for(ToyDetector(), LOSS_WEIGHT=0.0, ROI_HEAD={"ENABLED": True})
    terms = hook.losses(student(make_batch()))
    assert terms["loss_mimic"].item() == 0.0
    terms["loss_roi_reg"].backward()
    assert student.backbone[0].weight.grad.abs().sum() > 0
    assert hook.roi_head_.reg_layer.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("channels_last", [True, False])
def test_fused_distance_equals_the_loss_of_the_pooled_maps(channels_last):
    """pooled_distance_loss (the difference of the maps sampled once, its own backward, buffers
    kept between steps) gives roi_mimic_loss of the two pooled maps and its gradient, invalid
    ROIs left out, no NaN at zero distance, and stays right when two losses share a backward
    pass."""
    from st3d_plugin.distill.mimic import pooled_distance_loss, roi_mimic_loss
    from st3d_plugin.distill.roi_pooling import RoIGridSampler, roi_grid_pool

    generator = torch.Generator().manual_seed(4)
    teacher = torch.randn(2, 6, 16, 16, generator=generator)
    student = torch.randn(2, 6, 16, 16, generator=generator)
    if channels_last:
        teacher = teacher.contiguous(memory_format=torch.channels_last)
        student = student.contiguous(memory_format=torch.channels_last)
    rois = torch.cat([torch.rand(2, 9, 2, generator=generator) * torch.tensor([16.0, 16.0])
                      - torch.tensor([0.0, 8.0]), torch.zeros(2, 9, 1),
                      1 + torch.rand(2, 9, 3, generator=generator) * 3,
                      torch.rand(2, 9, 1, generator=generator) * 6], dim=-1)
    valid = torch.rand(2, 9, generator=generator) > 0.3
    rois[0, 0] = torch.tensor([4.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0])
    student[0, :, 6:10, 6:10] = teacher[0, :, 6:10, 6:10]  # ROI 0 at zero distance
    valid[0, 0] = True
    workspace: dict = {}
    for _ in range(2):  # the second step reuses the kept buffers
        ours = student.clone().requires_grad_(True)
        theirs = student.clone().requires_grad_(True)
        sampler = RoIGridSampler(rois, PC_RANGE, VOXEL, 2, 5, (16, 16))
        loss = pooled_distance_loss(teacher, ours, sampler, valid, workspace)
        expected = roi_mimic_loss(roi_grid_pool(teacher, rois, PC_RANGE, VOXEL, 2, 5),
                                  roi_grid_pool(theirs, rois, PC_RANGE, VOXEL, 2, 5), valid)
        torch.testing.assert_close(loss, expected, atol=1e-6, rtol=1e-5)
        loss.backward()
        expected.backward()
        assert torch.isfinite(ours.grad).all()
        torch.testing.assert_close(ours.grad, theirs.grad, atol=1e-6, rtol=1e-4)
    # two losses before one backward pass: the second does not reuse the first's buffer
    ours = student.clone().requires_grad_(True)
    twice = pooled_distance_loss(teacher, ours, sampler, valid, workspace) + \
        pooled_distance_loss(teacher * 2, ours, sampler, valid, workspace)
    twice.backward()
    theirs = student.clone().requires_grad_(True)
    pooled = roi_grid_pool(theirs, rois, PC_RANGE, VOXEL, 2, 5)
    (roi_mimic_loss(roi_grid_pool(teacher, rois, PC_RANGE, VOXEL, 2, 5), pooled, valid)
     + roi_mimic_loss(roi_grid_pool(teacher * 2, rois, PC_RANGE, VOXEL, 2, 5), pooled,
                      valid)).backward()
    torch.testing.assert_close(ours.grad, theirs.grad, atol=1e-6, rtol=1e-4)
    no_roi = pooled_distance_loss(teacher, student, sampler, torch.zeros_like(valid))
    assert no_roi.item() == 0.0
