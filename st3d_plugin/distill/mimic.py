"""MimicHook: the LiDAR Distillation feature-mimic loss as a training-loop hook.

The hook owns a frozen teacher (eval mode, no gradients) trained on the high-beam domain. At
each step it runs the teacher under ``no_grad`` on the teacher's scan of the same frame
(``batch['teacher']``, a sub-dict with the detector's input keys and the same ``gt_boxes``). It
then compares the BEV maps ``spatial_features_2d`` of both networks inside a set of regions:

    L_m = (1/N) sum_i (1/M_i) sum_j || b_t^ij - b_s^ij ||_2,      L = L_gt + LOSS_WEIGHT * L_m

Here i runs over the N regions of the batch and j over the M_i = GRID_SIZE^2 bilinear samples of
region i, laid out along its heading. The official code used axis-aligned masks. With
MIMIC_REGION ``roi``, the regions are the teacher's proposals after NMS, sampled 1:1 fg / bg
(:mod:`st3d_plugin.distill.roi_sampler`). ``gt`` uses the ground-truth boxes of class > 0.
``all`` uses every pixel of the map (N = B * H * W, M_i = 1), as in the paper's ablation. Only
the batch dict is read, so any detector that emits OpenPCDet batch dicts can be the student.
Both networks must share the BEV map's shape, as in the official code, where they share the
architecture.
"""
from __future__ import annotations

import os
import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import torch
from easydict import EasyDict
from torch import nn

from st3d_plugin.checks import is_bool, is_int, is_list, is_number
from st3d_plugin.config import KeyTable, resolve_keys
from st3d_plugin.distill.roi_head import LightRoIHead
from st3d_plugin.distill.roi_pooling import RoIGridSampler
from st3d_plugin.distill.roi_sampler import (Proposals, RoISamples, draw_rois, match_gt,
                                             select_proposals)
from st3d_plugin.engine.device import batch_to_device
from st3d_plugin.engine.hooks import HookBase
from st3d_plugin.errors import InputError
from st3d_plugin.models.fold import fold_batchnorm

MIMIC_REGIONS = ("roi", "gt", "all")


# key -> (default, check, what the check wants); the one place the DISTILL keys are declared
DISTILL_KEYS: KeyTable = {
    "LOSS_WEIGHT": (1.0, lambda v: is_number(v, 0), "a number >= 0"),
    "MIMIC_REGION": ("roi", lambda v: v in MIMIC_REGIONS, f"one of {list(MIMIC_REGIONS)}"),
    "GRID_SIZE": (7, lambda v: is_int(v, 1), "an int >= 1"),
    "NMS_PRE_MAXSIZE": (9000, lambda v: is_int(v, 1), "an int >= 1"),
    "NMS_POST_MAXSIZE": (512, lambda v: is_int(v, 1), "an int >= 1"),
    "NMS_THRESH": (0.8, lambda v: is_number(v, 0, 1), "in [0, 1]"),
    "ROI_PER_IMAGE": (128, lambda v: is_int(v, 1), "an int >= 1"),
    "FG_RATIO": (0.5, lambda v: is_number(v, 0, 1), "in [0, 1]"),
    "REG_FG_THRESH": (0.55, lambda v: is_number(v, 0, 1), "in [0, 1]"),
    "CLS_BG_THRESH_LO": (0.1, lambda v: is_number(v, 0, 1), "in [0, 1]"),
    "HARD_BG_RATIO": (0.8, lambda v: is_number(v, 0, 1), "in [0, 1]"),
    "SAMPLE_ROI_BY_EACH_CLASS": (True, is_bool, "a bool"),
    "ROI_HEAD": (None, lambda v: v is None or isinstance(v, Mapping), "a mapping (ROI_HEAD_KEYS)"),
}
ROI_HEAD_KEYS: KeyTable = {
    "ENABLED": (False, is_bool, "a bool"),
    "LOSS_WEIGHT": (1.0, lambda v: is_number(v, 0), "a number >= 0"),
    "FC_CHANNELS": ([256, 256], lambda v: is_list(v) and all(is_int(c, 1) for c in v),
                    "a list of ints >= 1"),
}


def resolve_distill_config(cfg: Optional[Mapping]) -> EasyDict:
    """The DISTILL section with defaults filled in; unknown keys and bad values are errors."""
    out = resolve_keys({} if cfg is None else cfg, DISTILL_KEYS, "DISTILL")
    if out.CLS_BG_THRESH_LO > out.REG_FG_THRESH:
        raise InputError(f"DISTILL.CLS_BG_THRESH_LO={out.CLS_BG_THRESH_LO} should be <= "
                         f"DISTILL.REG_FG_THRESH={out.REG_FG_THRESH}")
    if out.ROI_HEAD is not None and "LR" in out.ROI_HEAD:
        raise InputError("DISTILL.ROI_HEAD: unknown key 'LR' (removed): the ROI head trains in "
                         "the detector's optimiser, at OPTIMIZATION's lr and schedule, under its "
                         "GRAD_NORM_CLIP; delete the key")
    out.ROI_HEAD = resolve_keys(out.ROI_HEAD or {}, ROI_HEAD_KEYS, "DISTILL.ROI_HEAD")
    return out


class BevGeometry(NamedTuple):
    """Where LiDAR x, y fall on ``spatial_features_2d``: the point cloud range (6,), the voxel
    size (at least x, y) and the map's stride (x, y) on the voxel grid."""

    point_cloud_range: List[float]
    voxel_size: List[float]
    stride: Tuple[float, float]


def _floats(values: Any) -> List[float]:
    return [float(v) for v in (values.tolist() if isinstance(values, torch.Tensor) else values)]


def bev_geometry(batch: Mapping[str, Any], point_cloud_range: Optional[Sequence[float]] = None,
                 voxel_size: Optional[Sequence[float]] = None) -> BevGeometry:
    """The map geometry of a forwarded batch.

    Range and voxel size come from the arguments when given, else from the batch (our
    detectors record ``point_cloud_range`` and ``voxel_size``). The stride is the batch's
    ``spatial_features_2d_stride``; detectors that do not report it (OpenPCDet's) get the
    voxel grid's size over the map's size, which is exact whenever the grid divides by the stride.
    """
    if point_cloud_range is None or voxel_size is None:
        missing = [key for key in ("point_cloud_range", "voxel_size") if key not in batch]
        if missing:
            raise InputError(f"the batch has no {missing}: pass point_cloud_range and "
                             "voxel_size (the dataset's) to MimicHook")
    pc_range = _floats(batch["point_cloud_range"] if point_cloud_range is None
                       else point_cloud_range)
    voxel = _floats(batch["voxel_size"] if voxel_size is None else voxel_size)
    if len(pc_range) != 6 or len(voxel) < 2:
        raise InputError(f"point_cloud_range={pc_range} should have 6 values and "
                         f"voxel_size={voxel} at least 2")
    if "spatial_features_2d_stride" in batch:
        stride = float(batch["spatial_features_2d_stride"])
        return BevGeometry(pc_range, voxel, (stride, stride))
    height, width = batch["spatial_features_2d"].shape[-2:]
    grid_x = round((pc_range[3] - pc_range[0]) / voxel[0])
    grid_y = round((pc_range[4] - pc_range[1]) / voxel[1])
    return BevGeometry(pc_range, voxel, (grid_x / width, grid_y / height))


def roi_mimic_loss(pooled_teacher: torch.Tensor, pooled_student: torch.Tensor,
                   valid: torch.Tensor, channel_dim: int = 2) -> torch.Tensor:
    """L_m over the valid (B, R) regions of pooled maps, (B, R, C, G, G) as
    :func:`~st3d_plugin.distill.roi_pooling.roi_grid_pool` gives them or, with
    ``channel_dim=-1``, (B, R, G*G, C) as :class:`RoIGridSampler` does; 0 without regions."""
    if not bool(valid.any()):
        return pooled_student.new_zeros(())
    distance = torch.linalg.vector_norm(pooled_teacher - pooled_student, dim=channel_dim)
    return distance.flatten(2).mean(dim=-1)[valid].mean()


def pooled_distance_loss(teacher_features: torch.Tensor, student_features: torch.Tensor,
                         sampler: RoIGridSampler, valid: torch.Tensor,
                         workspace: Optional[dict] = None) -> torch.Tensor:
    """L_m of :func:`roi_mimic_loss` over the valid (B, R) ROIs of ``sampler``, from the maps
    (:meth:`RoIGridSampler.weighted_distance`: the same value up to rounding, for a fraction
    of the memory traffic; ``workspace`` keeps its buffers between calls); 0 without
    regions."""
    if not bool(valid.any()):
        return student_features.new_zeros(())
    points = sampler.shape[2] ** 2
    weights = (valid.to(student_features.dtype) / (valid.sum() * points))
    weights = weights[..., None].expand(-1, -1, points).reshape(-1)
    return sampler.weighted_distance(teacher_features, student_features, weights, workspace)


def map_mimic_loss(teacher_features: torch.Tensor, student_features: torch.Tensor
                   ) -> torch.Tensor:
    """L_m over every BEV pixel (MIMIC_REGION ``all``)."""
    return torch.linalg.vector_norm(teacher_features - student_features, dim=1).mean()


def _lowest_priority() -> None:
    """The calling thread at the lowest CPU priority (Linux: niceness is per thread): the ROI
    matching then runs on the cycles torch's threads leave idle and takes fewer of theirs (in
    benchmarks/bench_distill_cost.py's rounds, 1.44-1.53x against 1.48-1.58x with the priority
    left alone by a local edit; docs/distillation.md, Cost); it still gets a whole core while
    the step waits for it. Elsewhere the priority is left alone, as a process-wide call would
    lower the process."""
    if sys.platform.startswith("linux"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except OSError:  # a sandbox without setpriority: equal priority, still correct
            pass


Matched = Tuple[Proposals, torch.Tensor, torch.Tensor]  # proposals, their best gt's IoU, that gt
TeacherSide = Tuple[Dict[str, Any], Optional[Matched]]  # the teacher's outputs, their matching


def _start_worker(device: torch.device) -> None:
    """The worker thread at the lowest priority and, on a GPU, on the hook's device (a new
    thread's current CUDA device is the first one, whatever the rank's is)."""
    _lowest_priority()
    if device.type == "cuda":
        torch.cuda.set_device(device)


class _Pending(NamedTuple):
    """The teacher's side of one step, under way: the teacher input it reads (to know the
    batch again) and the worker's result, the teacher's outputs and its ROI matching (None:
    no ROIs needed)."""

    teacher_input: Any
    side: Future


def _done(value: Any) -> Future:
    """A future that already holds ``value`` (a side computed without the worker)."""
    future: Future = Future()
    future.set_result(value)
    return future


class MimicHook(HookBase):
    """Adds ``loss_mimic`` (and, with DISTILL.ROI_HEAD.ENABLED, ``loss_roi_cls`` and
    ``loss_roi_reg``) to a training loop.

    ``cfg`` is the DISTILL section (keys: :data:`DISTILL_KEYS`, :data:`ROI_HEAD_KEYS`).
    ``point_cloud_range`` and ``voxel_size`` (the dataset's) place LiDAR x, y on the BEV map;
    they are needed only for detectors that do not record them in the batch (see
    :func:`bev_geometry`). The ROI head is built on the first ``losses`` call (the map's
    channel count sizes it) and handed to ``add_trainable``: the trainer puts it in its
    optimiser, so it is clipped, scheduled and averaged over DDP ranks with the student. Outside
    the engine's ``Trainer``, call ``prepare(device)`` once, add ``losses(batch)`` after the
    student's forward pass (``before_step(batch)`` before it overlaps the teacher's ROI matching
    with that pass; ``after_train()`` then stops its worker) and, with the ROI head, add
    ``roi_head_``'s parameters to your optimiser after the first call.
    """

    def __init__(self, teacher: nn.Module, cfg: Optional[Mapping], *,
                 point_cloud_range: Optional[Sequence[float]] = None,
                 voxel_size: Optional[Sequence[float]] = None) -> None:
        self.teacher = teacher
        self.cfg = cfg
        self.point_cloud_range = point_cloud_range
        self.voxel_size = voxel_size
        self.cfg_: Optional[EasyDict] = None
        self.device_: Optional[torch.device] = None  # prepare's: where the teacher runs
        self.roi_head_: Optional[LightRoIHead] = None
        self.roi_channels_: Optional[int] = None  # the map's channels the head was built for
        self._workspace: Dict[str, torch.Tensor] = {}  # the mimic loss's buffers, kept
        self._worker: Optional[ThreadPoolExecutor] = None  # one thread: the teacher's side
        self._pending: Optional[_Pending] = None  # the teacher's side of the current step
        self._ahead: Optional[_Pending] = None  # prefetch's: that of the next batch

    # -- set-up ------------------------------------------------------------------------------
    def before_train(self) -> None:
        self.prepare(self.trainer.context.device)

    def prepare(self, device: torch.device) -> None:
        """Check the config, freeze the teacher (its BatchNorms folded into the layers before
        them: the same function, a tenth less work; a dense head that can decode on demand
        set to, so the NMS decodes only the boxes it reads) and move it to ``device``."""
        self.cfg_ = resolve_distill_config(self.cfg)
        self.device_ = torch.device(device)
        self.teacher.to(device)
        self.teacher.eval()
        fold_batchnorm(self.teacher)
        head = getattr(self.teacher, "dense_head", None)
        if hasattr(head, "frame_boxes"):  # the NMS decodes the few boxes it reads (FrameBoxes)
            head.decode_in_eval = False
        for param in self.teacher.parameters():
            param.requires_grad_(False)

    def _build_roi_head(self, channels: int, device: torch.device,
                        weights: Optional[Mapping[str, torch.Tensor]] = None) -> LightRoIHead:
        """The head for a map of ``channels``, handed to the trainer: on first use, or with
        ``weights`` when a resume restores it (before the trainer loads its optimiser state,
        which holds the head's)."""
        cfg = self.cfg_ if self.cfg_ is not None else resolve_distill_config(self.cfg)
        head = LightRoIHead(channels, cfg.GRID_SIZE, cfg.ROI_HEAD.FC_CHANNELS).to(device)
        if weights is not None:
            head.load_state_dict(weights)
        self.roi_head_, self.roi_channels_ = head, channels
        self.add_trainable(head)
        return head

    # -- per step ----------------------------------------------------------------------------
    def _teacher_forward(self, batch: Mapping[str, Any], device: torch.device) -> Dict[str, Any]:
        if "teacher" not in batch:
            raise InputError("batch has no 'teacher' entry: distillation needs the paired "
                             "dataset wrapper that adds the teacher's scan of each frame")
        teacher_batch = batch_to_device(dict(batch["teacher"]), device)
        # inference mode, not only no_grad: no autograd bookkeeping at all (20 % of the
        # teacher's forward on a CPU); its outputs only enter the loss as constants
        with torch.inference_mode():
            return self.teacher(teacher_batch)

    def _needs_samples(self) -> bool:
        return self.cfg_.MIMIC_REGION == "roi" or self.cfg_.ROI_HEAD.ENABLED

    def _match(self, teacher_out: Mapping[str, Any], gt_boxes: Any) -> Matched:
        """The teacher's proposals after NMS and their best gt: all of the ROI sampling that
        draws no random number. ``gt_boxes`` may still be numpy (a pcdet batch before its
        model converts it); ``match_gt`` casts to the proposals' dtype, so the gt compares as
        the converted one would."""
        cfg = self.cfg_
        boxes = teacher_out.get("batch_box_preds")
        if boxes is None:  # a head that decodes on demand (prepare)
            boxes = self.teacher.dense_head.frame_boxes(teacher_out)
        proposals = select_proposals(boxes, teacher_out["batch_cls_preds"], cfg.NMS_PRE_MAXSIZE,
                                     cfg.NMS_POST_MAXSIZE, cfg.NMS_THRESH)
        gt_boxes = torch.as_tensor(gt_boxes, device=proposals.boxes.device)
        return (proposals, *match_gt(proposals, gt_boxes, cfg.SAMPLE_ROI_BY_EACH_CLASS))

    def _matched(self, teacher_out: Dict[str, Any], gt_boxes: Any) -> TeacherSide:
        matched = self._match(teacher_out, gt_boxes) if self._needs_samples() else None
        return teacher_out, matched

    def _teacher_side(self, batch: Mapping[str, Any]) -> TeacherSide:
        """The teacher's outputs for ``batch`` and their ROI matching: everything of a step
        that reads the batch alone."""
        return self._matched(self._teacher_forward(batch, self.device_), batch["gt_boxes"])

    def _draw(self, matched: Matched) -> RoISamples:
        cfg = self.cfg_
        return draw_rois(*matched, cfg.ROI_PER_IMAGE, cfg.FG_RATIO, cfg.REG_FG_THRESH,
                         cfg.CLS_BG_THRESH_LO, cfg.HARD_BG_RATIO)

    def _submit(self, function: Any, *args: Any) -> Future:
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mimic-teacher",
                                              initializer=_start_worker, initargs=(self.device_,))
        return self._worker.submit(function, *args)

    def _check_prepared(self) -> None:
        if self.cfg_ is None:
            raise RuntimeError("MimicHook.prepare(device) (or before_train) must run first")

    def prefetch(self, batch: Dict[str, Any]) -> None:
        """The teacher's side of the next step's ``batch`` (its forward pass, NMS and ROI
        matching) started on the worker thread, to run while this step trains the student:
        the teacher is frozen, so that side reads the batch alone, and on 2 cores a plain step
        leaves about a quarter of the CPU idle (docs/distillation.md, Cost). The worker takes one
        job at a time in order, so this step's own side, started before, is done first."""
        self._check_prepared()
        self._drop_ahead()
        if batch.get("teacher") is not None:  # else that step's before_step says what is wrong
            self._ahead = _Pending(batch["teacher"], self._submit(self._teacher_side, batch))

    def before_step(self, batch: Dict[str, Any]) -> None:
        """The teacher's side of this step: the one ``prefetch`` started when it was for this
        batch; else the teacher's forward pass now, and its ROI matching on the worker thread,
        where the NMS and the matching (numpy and small torch operations on one core) run while
        the student's forward pass keeps torch's threads busy. :meth:`losses` collects it; the
        random draws stay there, in the step's order, so a step equals a serial one bit for
        bit."""
        self._check_prepared()
        self._collect_pending()  # a step that failed before its losses leaves one behind
        ahead = self._ahead
        if ahead is not None and ahead.teacher_input is batch.get("teacher"):
            self._ahead, self._pending = None, ahead
            return
        self._drop_ahead()  # a prefetch for another batch
        teacher_out = self._teacher_forward(batch, self.device_)
        side = (self._submit(self._matched, teacher_out, batch["gt_boxes"])
                if self._needs_samples() else _done((teacher_out, None)))
        self._pending = _Pending(batch.get("teacher"), side)

    def _collect_pending(self) -> Optional[_Pending]:
        """The pending teacher side, finished (so no worker outlives its step)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.side.exception()  # waits; an error is raised where it is used
        return pending

    def _drop_ahead(self) -> None:
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            ahead.side.exception()  # waits: a prefetch no step will use

    def after_train(self) -> None:
        self._collect_pending()
        self._drop_ahead()
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        """``loss_mimic`` = LOSS_WEIGHT * L_m from the student's already computed batch (the
        teacher's side from :meth:`before_step` when it ran for this batch, else here)."""
        self._check_prepared()
        cfg = self.cfg_
        student = batch["spatial_features_2d"]
        pending = self._collect_pending()
        if pending is not None and pending.teacher_input is batch.get("teacher"):
            teacher_out, matched = pending.side.result()
        else:
            teacher_out, matched = self._matched(
                self._teacher_forward(batch, student.device), batch["gt_boxes"])
        teacher = teacher_out["spatial_features_2d"].detach()
        if teacher.shape != student.shape:
            raise InputError(f"teacher spatial_features_2d {tuple(teacher.shape)} should have "
                             f"the student's shape {tuple(student.shape)}: distillation needs "
                             "the same BEV map (same architecture and voxel grid)")
        gt_boxes = batch["gt_boxes"]
        samples = self._draw(matched) if matched is not None else None
        geometry = bev_geometry(batch, self.point_cloud_range, self.voxel_size)

        def sampler(rois: torch.Tensor) -> RoIGridSampler:
            return RoIGridSampler(rois[..., :7], geometry.point_cloud_range, geometry.voxel_size,
                                  geometry.stride, cfg.GRID_SIZE, student.shape[-2:],
                                  student.dtype)

        pooled_student = None  # (B, R, G*G, C) at the sampled ROIs
        if cfg.MIMIC_REGION == "all":
            loss = map_mimic_loss(teacher, student)
        else:
            rois, valid = ((gt_boxes, gt_boxes[..., -1] > 0) if cfg.MIMIC_REGION == "gt"
                           else (samples.rois, samples.valid))
            grids = sampler(rois)
            if cfg.ROI_HEAD.ENABLED and cfg.MIMIC_REGION == "roi":  # the head reads the student's
                pooled_student = grids.sample(student)
                loss = roi_mimic_loss(grids.sample(teacher), pooled_student, valid,
                                      channel_dim=-1)
            else:
                loss = pooled_distance_loss(teacher, student, grids, valid, self._workspace)
        out = {"loss_mimic": cfg.LOSS_WEIGHT * loss}
        if cfg.ROI_HEAD.ENABLED:
            if pooled_student is None:
                pooled_student = sampler(samples.rois).sample(student)
            batch_size, num_rois = pooled_student.shape[:2]
            grid = cfg.GRID_SIZE
            pooled_student = pooled_student.view(batch_size, num_rois, grid, grid, -1) \
                .permute(0, 1, 4, 2, 3)  # (B, R, C, G, G), the head's layout
            out.update(self._roi_head_losses(pooled_student, samples))
        return out

    def _roi_head_losses(self, pooled: torch.Tensor, samples: RoISamples
                         ) -> Dict[str, torch.Tensor]:
        head = self.roi_head_ if self.roi_head_ is not None else \
            self._build_roi_head(pooled.shape[2], pooled.device)
        valid = samples.valid
        cls_logits, residuals = head(pooled[valid])
        terms = head.loss(cls_logits, residuals, samples.rois[valid], samples.gt_of_rois[valid],
                          samples.ious[valid], self.cfg_.REG_FG_THRESH)
        return {name: self.cfg_.ROI_HEAD.LOSS_WEIGHT * value for name, value in terms.items()}

    # -- checkpoint --------------------------------------------------------------------------
    def state_dict(self) -> Dict[str, Any]:
        """The ROI head's weights (its optimiser state is in the trainer's optimiser's)."""
        if self.roi_head_ is None:
            return {}
        return {"roi_head": self.roi_head_.state_dict(), "channels": self.roi_channels_}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        if not state:
            return
        if "channels" not in state:
            raise InputError("the checkpoint's MimicHook state is from before the ROI head "
                             "trained in the loop's optimiser (it has its own); start the stage "
                             "afresh in a new output folder")
        self._build_roi_head(int(state["channels"]), torch.device("cpu"), state["roi_head"])
