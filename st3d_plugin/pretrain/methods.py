"""The built-in pretraining methods: ``source``, ``sn`` and ``lidar_distill``."""
from __future__ import annotations

import copy
from typing import Any, Mapping

from st3d_plugin.distill.progressive import RunOptions, run_progressive
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.pipeline import train_detector
from st3d_plugin.errors import InputError
from st3d_plugin.pretrain.registry import PretrainJob, PretrainResult, register_pretrain

SN_OP = "normalize_object_size"


def _single_stage(job: PretrainJob, method: str) -> None:
    if job.stage_ckpt is not None:
        raise InputError(f"--stage_ckpt applies to multi-stage methods (lidar_distill), not "
                         f"--pretrain {method}")


def _train_source(job: PretrainJob, cfg: Mapping[str, Any]) -> PretrainResult:
    trainer = train_detector(cfg, job.output_dir, job.options, epochs=job.epochs,
                             init_ckpt=job.init_ckpt)
    ckpt_dir = job.output_dir / "ckpt"
    return PretrainResult(ckpt_dir / checkpoint_name(trainer.epoch),
                          f"trained {trainer.epoch} epochs ({trainer.iteration} iterations); "
                          f"checkpoints in {ckpt_dir}")


@register_pretrain("source")
def source(job: PretrainJob) -> PretrainResult:
    """Plain supervised training on the source (the config's DATA_CONFIG)."""
    _single_stage(job, "source")
    return _train_source(job, job.cfg)


def with_size_normalisation(cfg: Mapping[str, Any]) -> Any:
    """A copy of ``cfg`` whose source augmentation starts with ``normalize_object_size`` using
    the config's SN.SIZE_RES (the target's mean object size minus the source's)."""
    size_res = (cfg.get("SN") or {}).get("SIZE_RES")
    if size_res is None:
        raise InputError("--pretrain sn needs SN.SIZE_RES in the config: [dl, dw, dh] metres, "
                         "the target's mean object size minus the source's")
    out = copy.deepcopy(cfg)
    augmentor = out["DATA_CONFIG"].setdefault("DATA_AUGMENTOR", {})
    ops = list(augmentor.get("AUG_CONFIG_LIST") or [])
    if any(op.get("NAME") == SN_OP for op in ops):
        raise InputError(f"--pretrain sn adds {SN_OP} itself; DATA_CONFIG.DATA_AUGMENTOR "
                         f"already lists it (remove it, or use --pretrain source)")
    augmentor["AUG_CONFIG_LIST"] = [{"NAME": SN_OP, "SIZE_RES": list(size_res)}] + ops
    return out


@register_pretrain("sn")
def sn(job: PretrainJob) -> PretrainResult:
    """Source training with ST3D's statistical normalisation of object sizes."""
    _single_stage(job, "sn")
    return _train_source(job, with_size_normalisation(job.cfg))


@register_pretrain("lidar_distill")
def lidar_distill(job: PretrainJob) -> PretrainResult:
    """Algorithm 1: teacher on the source, then one distilled student per beam stage."""
    if job.init_ckpt is not None:
        raise InputError("--ckpt with --pretrain lidar_distill: give the teacher as "
                         "LIDAR_DISTILL.TEACHER_CKPT instead")
    cfg = job.cfg
    if job.epochs is not None and "LIDAR_DISTILL" in cfg:
        cfg = copy.deepcopy(cfg)
        cfg["LIDAR_DISTILL"]["STAGE_EPOCHS"] = job.epochs
    result = run_progressive(cfg, job.output_dir, RunOptions.of(job.options, job.stage_ckpt))
    return PretrainResult(result.final_checkpoint,
                          f"LiDAR Distillation done; final student {result.final_checkpoint}; "
                          f"summary in {job.output_dir / 'summary.txt'}")
