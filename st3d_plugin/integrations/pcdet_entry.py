"""The entry point a patched ST3D ``tools/train.py --pretrain METHOD`` calls (patches/README.md).

:func:`pretrain` runs inside ST3D's ``main()`` after the model is built, before ST3D loads
``--pretrained_model``. For ``lidar_distill`` it finds the ``configs/pcdet/`` file of the run,
plans the stages (Eq. 2 and Algorithm 1, or the file's STAGES) and trains them with
:func:`st3d_plugin.integrations.pcdet_stages.run_pcdet_stages` on ST3D's own model and source
dataset. It saves the last student as ``output_dir/lidar_distill/final.pth`` in pcdet's format
and returns that path when ST3D should self-train from it (``cfg.SELF_TRAIN``), else None.
"""
from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any, List, Mapping, Optional, Tuple

import torch
from easydict import EasyDict

from st3d_plugin.config import CONFIG_ROOT, KeyTable, load_config, resolve_keys
from st3d_plugin.distill.mimic import resolve_distill_config
from st3d_plugin.distill.progressive import LD_KEYS, plan_from_config, stage_epochs
from st3d_plugin.engine.distributed import DistContext, barrier
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.pipeline import TRAINING_SECTIONS
from st3d_plugin.errors import InputError
from st3d_plugin.integrations.pcdet_adapter import export_pcdet_checkpoint, pcdet_beam_labels
from st3d_plugin.integrations.pcdet_stages import PcdetStageSettings, run_pcdet_stages
from st3d_plugin.integrations.st3d_patch import PCDET_METHODS

METHOD = "lidar_distill"
PCDET_CONFIGS = CONFIG_ROOT / "pcdet"
FINAL_NAME = "final.pth"

# the LIDAR_DISTILL keys of configs/pcdet/ (docs/st3d_integration.md, "The configs")
PCDET_LD_KEYS: KeyTable = {
    **{key: LD_KEYS[key] for key in ("SOURCE_PROFILE", "TARGET_PROFILE", "STAGES",
                                     "STAGE_EPOCHS", "INIT_STUDENT_FROM_TEACHER", "DISTILL",
                                     "BEAM_LABELS")},
    "TEACHER_CHECKPOINT": ("last", lambda v: v == "last",
                           "'last' (the adapter does not evaluate stages on the target, so it "
                           "cannot pick the 'best' one)"),
    "PCDET_SET": ([], lambda v: isinstance(v, (list, tuple)) and len(v) % 2 == 0,
                  "a list of KEY VALUE pairs"),
}
# the adapter evaluates no stage: what a model is evaluated on is the config given to test.py
EVAL_ON_REMOVED = (
    "LIDAR_DISTILL.EVAL_ON was removed: it was accepted and did nothing, as the adapter "
    "evaluates no stage. A model is evaluated on the DATA_CONFIG_TAR of the --cfg_file given to "
    "ST3D's test.py: for 'target' the ST3D config itself, for 'source_thinned' the "
    "cfgs/kitti-ld_models/<detector>_st3d_<mode>.yaml that 'st3d-ld patch --kitti-configs' writes "
    "(KITTI val thinned to the mode). Delete the key (docs/st3d_integration.md)")


def require_pcdet() -> Any:
    """pcdet, or an InputError saying what is missing."""
    try:
        return importlib.import_module("pcdet")
    except ImportError as exc:
        raise InputError(f"--pretrain {METHOD} runs inside an ST3D / OpenPCDet environment, but "
                         f"pcdet is not importable ({exc}); run train.py from the ST3D checkout "
                         "with pcdet installed (docs/st3d_integration.md, step 1)") from exc


def _same_config(cfg_file: str, st3d_base: str) -> bool:
    """``cfg_file`` (as given to train.py, relative to tools/ or absolute) names ST3D_BASE."""
    given = Path(os.path.normpath(cfg_file)).as_posix()
    base = Path(os.path.normpath(st3d_base)).as_posix()
    return given == base or given.endswith("/" + base)


def find_pretrain_config(method: str, cfg_file: str, pretrain_cfg: Optional[str],
                         root: Path = PCDET_CONFIGS) -> Tuple[Path, EasyDict]:
    """``--pretrain_cfg``, or the one file under ``root`` for ``method`` and ``--cfg_file``."""
    if pretrain_cfg is not None:
        path = Path(pretrain_cfg)
        cfg = load_config(path)
        if cfg.get("PRETRAIN_METHOD") != method:
            raise InputError(f"--pretrain_cfg {path}: PRETRAIN_METHOD="
                             f"{cfg.get('PRETRAIN_METHOD')!r} should be {method!r}")
        if not _same_config(cfg_file, str(cfg.get("ST3D_BASE", ""))):
            raise InputError(f"--pretrain_cfg {path}: its ST3D_BASE={cfg.get('ST3D_BASE')!r} "
                             f"should be the --cfg_file {cfg_file!r}")
        return path, cfg
    hits: List[Tuple[Path, EasyDict]] = []
    for path in sorted(root.rglob("*.yaml")):
        cfg = load_config(path)
        if cfg.get("PRETRAIN_METHOD") == method and "ST3D_BASE" in cfg and \
                _same_config(cfg_file, cfg.ST3D_BASE):
            hits.append((path, cfg))
    if len(hits) != 1:
        names = [str(p.relative_to(root)) for p, _ in hits]
        raise InputError(f"--cfg_file {cfg_file!r}: {len(hits)} configs under {root} have "
                         f"PRETRAIN_METHOD {method!r} and this ST3D_BASE {names}; give "
                         "--pretrain_cfg FILE")
    return hits[0]


def resolve_pcdet_ld(block: Optional[Mapping]) -> EasyDict:
    """LIDAR_DISTILL of a configs/pcdet/ file, checked, with defaults and TARGET_MODE None."""
    if not isinstance(block, Mapping):
        raise InputError("the --pretrain config lacks its LIDAR_DISTILL section")
    if "EVAL_ON" in block:
        raise InputError(EVAL_ON_REMOVED)
    ld = resolve_keys(block, PCDET_LD_KEYS, "LIDAR_DISTILL")
    if (ld.TARGET_PROFILE is None) == (ld.STAGES is None):
        raise InputError("LIDAR_DISTILL should set exactly one of TARGET_PROFILE and STAGES")
    ld.TARGET_MODE = None
    ld.DISTILL = resolve_distill_config(ld.DISTILL)
    pcdet_beam_labels(ld.BEAM_LABELS)
    return ld


def _stage_data(ld_cfg: Mapping, ld: Mapping, cfg: Any, source_set: Any, logger: Any
                ) -> Tuple[Any, Any]:
    """The config and dataset the stages train with: ST3D's own, unless PRETRAIN_ST3D_CFG is
    another file or PCDET_SET changes it; then a copy is read and the dataset rebuilt by pcdet."""
    if ld_cfg.get("PRETRAIN_ST3D_CFG", ld_cfg.ST3D_BASE) == ld_cfg.ST3D_BASE and not ld.PCDET_SET:
        return cfg, source_set
    from pcdet.config import cfg_from_list, cfg_from_yaml_file
    from pcdet.datasets import build_dataloader

    stage_cfg = EasyDict({key: cfg[key] for key in ("ROOT_DIR", "LOCAL_RANK") if key in cfg})
    cfg_from_yaml_file(ld_cfg.get("PRETRAIN_ST3D_CFG", ld_cfg.ST3D_BASE), stage_cfg)
    if ld.PCDET_SET:
        cfg_from_list([str(v) for v in ld.PCDET_SET], stage_cfg)
    dataset, _, _ = build_dataloader(dataset_cfg=stage_cfg.DATA_CONFIG,
                                     class_names=stage_cfg.CLASS_NAMES, batch_size=1, dist=False,
                                     workers=0, logger=logger, training=True)
    return stage_cfg, dataset


def _context(args: Any, model: torch.nn.Module) -> DistContext:
    device = next(model.parameters()).device
    if getattr(args, "launcher", "none") == "none" or not torch.distributed.is_initialized():
        return DistContext(0, 1, device)
    return DistContext(torch.distributed.get_rank(), torch.distributed.get_world_size(), device)


def run_lidar_distill(*, args: Any, cfg: Any, model: torch.nn.Module, source_set: Any,
                      logger: Any, output_dir: os.PathLike | str) -> Optional[str]:
    """:func:`pretrain` after the pcdet check (what CI runs with stand-ins for pcdet)."""
    path, ld_cfg = find_pretrain_config(METHOD, args.cfg_file, args.pretrain_cfg)
    ld = resolve_pcdet_ld(ld_cfg.get("LIDAR_DISTILL"))
    stage_cfg, dataset = _stage_data(ld_cfg, ld, cfg, source_set, logger)
    source_beams, stages = plan_from_config(ld)
    optim_cfg = stage_cfg["OPTIMIZATION"]
    epochs = stage_epochs(ld, len(stages), optim_cfg["NUM_EPOCHS"])
    context = _context(args, model)
    # ST3D's train.py has divided --batch_size by the processes: ours is their total
    per_process = args.batch_size or optim_cfg["BATCH_SIZE_PER_GPU"]
    read = {key: stage_cfg[key] for key in TRAINING_SECTIONS if key in stage_cfg}
    settings = PcdetStageSettings(
        config={**read, "LIDAR_DISTILL": ld_cfg["LIDAR_DISTILL"]}, distill_cfg=ld.DISTILL,
        beam_label_source=ld.BEAM_LABELS, init_student_from_teacher=ld.INIT_STUDENT_FROM_TEACHER,
        options=TrainOptions(context, batch_size=per_process * context.world_size,
                             workers=args.workers, progress=context.is_main))
    teacher = None if args.pretrained_model is None else Path(args.pretrained_model)
    logger.info("st3d_plugin %s (%s): %d-beam source -> %s, epochs %s, teacher %s", METHOD,
                path, source_beams, " -> ".join(st.name for st in stages), epochs,
                teacher or "trained first (stage 0)")
    run_dir = Path(output_dir) / METHOD
    summaries = run_pcdet_stages(model, dataset, stages, epochs, run_dir, settings,
                                 teacher_ckpt=teacher, log=logger.info)
    last = Path(summaries[-1].checkpoint)
    final = run_dir / FINAL_NAME
    if context.is_main:
        export_pcdet_checkpoint(last, final)
        logger.info("st3d_plugin %s: last student %s saved as %s", METHOD, last, final)
    barrier()
    return str(final) if "SELF_TRAIN" in cfg else None


def pretrain(*, args: Any, cfg: Any, model: torch.nn.Module, source_set: Any, logger: Any,
             output_dir: os.PathLike | str) -> Optional[str]:
    """Run ``args.pretrain`` on ST3D's model and source set; return the checkpoint ST3D should
    start from, or None when pretraining was the whole job (``cfg`` has no SELF_TRAIN)."""
    require_pcdet()
    if args.pretrain not in PCDET_METHODS:
        raise InputError(f"--pretrain {args.pretrain}: the pcdet adapter runs "
                         f"{', '.join(map(repr, PCDET_METHODS))} only; train {args.pretrain!r} "
                         f"with 'st3d-ld train --pretrain "
                         f"{args.pretrain}' or ST3D's own train.py")
    return run_lidar_distill(args=args, cfg=cfg, model=model, source_set=source_set,
                             logger=logger, output_dir=output_dir)
