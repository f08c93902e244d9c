"""ST3D's self-training on the unlabelled target, from a pretrained checkpoint, on our one loop.

``self_train`` reads ST3D's keys: ``DATA_CONFIG_TAR`` (the target) and ``SELF_TRAIN`` (declared
once in :data:`SELF_TRAIN_KEYS`, with ST3D's behaviour for a missing key as the default). Our
one addition is ``SELF_TRAIN.OPTIMIZATION``: keys that replace ``OPTIMIZATION``'s for the
self-training (ST3D runs it from a separate config; ours shares the YAML with the pretraining).

Output under ``output_dir``: ``ckpt/checkpoint_epoch_N.pth``, ``ps_label/ps_label_eN.npz`` (one
bank per update), ``tensorboard/``, ``config.yaml`` and ``eval/<checkpoint>/`` (KITTI AP of the
last epoch on the target's test split). Rerunning resumes from the newest checkpoint and the
bank it was trained with.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from easydict import EasyDict

from st3d_plugin.checks import is_bool, is_int, is_list, is_number
from st3d_plugin.config import REQUIRED, resolve_keys
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.distributed import DistContext, barrier, seed_everything
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.factory import build_trainer
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.pipeline import TRAINING_SECTIONS, load_weights, resolve_batch_and_epochs
from st3d_plugin.engine.run_record import claim_run_dir
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike, atomic_write_text
from st3d_plugin.models.build import build_detector
from st3d_plugin.selftrain.calibration import calibrate_bands
from st3d_plugin.selftrain.hooks import CurriculumHook, PseudoLabelHook, SourceMixHook
from st3d_plugin.selftrain.memory_ensemble import ENSEMBLES
from st3d_plugin.selftrain.pseudo_labels import update_epochs
from st3d_plugin.selftrain.target_dataset import build_target, low_beam_view, parse_pseudo_beams

LOGGER = logging.getLogger(__name__)
# what self-training reads (the source split for calibration and SRC mixing included)
SELF_TRAIN_SECTIONS = TRAINING_SECTIONS + ("DATA_CONFIG_TAR", "SELF_TRAIN")


def _scores(v: Any) -> bool:
    return is_list(v) and len(v) > 0 and all(is_number(x, 0, 1) for x in v)


def _epochs(v: Any) -> bool:
    return is_list(v) and all(is_int(x, 0) for x in v)


# key: (default, check, what the check wants) or a nested table; the one place the keys live
SELF_TRAIN_KEYS: Dict[str, Any] = {
    "SCORE_THRESH": (REQUIRED, _scores, "a list of scores in [0, 1], one per class or one"),
    "NEG_THRESH": ([0.0], _scores, "a list of scores in [0, 1], one per class or one"),
    "UPDATE_PSEUDO_LABEL": (REQUIRED, _epochs, "a list of epochs >= 0"),
    "UPDATE_PSEUDO_LABEL_INTERVAL": (REQUIRED, lambda v: is_int(v, 1), "an int >= 1"),
    "INIT_PS": (None, lambda v: v is None or isinstance(v, str), "a .npz bank path or None"),
    "SRC": {
        "USE_DATA": (False, is_bool, "a bool"),
        "USE_GRAD": (False, is_bool, "a bool"),
        "LOSS_WEIGHT": (1.0, lambda v: is_number(v, 0), "a number >= 0"),
        # the source scans thinned as DATA_CONFIG_TAR.PSEUDO_BEAMS thins a pseudo target: after
        # LiDAR Distillation, the scans of its last stage, which the student last trained on
        "PSEUDO_BEAMS": (None, lambda v: v is None or isinstance(v, Mapping),
                         "None or a mapping {SOURCE_PROFILE, MODE, BEAM_LABELS}"),
    },
    "TAR": {
        "USE_DATA": (True, lambda v: v is True, "True (self-training trains on the target)"),
        "LOSS_WEIGHT": (1.0, lambda v: is_number(v, 0), "a number >= 0"),
    },
    "PROG_AUG": {
        "ENABLED": (False, is_bool, "a bool"),
        "UPDATE_AUG": ([], _epochs, "a list of epochs >= 0"),
        "SCALE": (1.0, lambda v: is_number(v) and v > 0, "a number > 0"),
    },
    "MEMORY_ENSEMBLE": {
        "ENABLED": (False, is_bool, "a bool"),
        "NAME": ("consistency_ensemble", lambda v: v in ENSEMBLES, f"one of {sorted(ENSEMBLES)}"),
        "IOU_THRESH": (0.1, lambda v: is_number(v, 0, 1), "in [0, 1]"),
        "NMS_CONFIG": {
            "NMS_TYPE": ("nms_gpu", lambda v: v in ("nms_gpu", "nms_cpu"),
                         "nms_gpu or nms_cpu (both are our rotated NMS)"),
            "MULTI_CLASSES_NMS": (False, lambda v: v is False,
                                  "False (the ensemble already works per class)"),
            "NMS_PRE_MAXSIZE": (512, lambda v: is_int(v, 1), "an int >= 1"),
            "NMS_POST_MAXSIZE": (100, lambda v: is_int(v, 1), "an int >= 1"),
            "NMS_THRESH": (0.1, lambda v: is_number(v, 0, 1), "in [0, 1]"),
        },
        "MEMORY_VOTING": {
            "ENABLED": (False, is_bool, "a bool"),
            "IGNORE_THRESH": (2, lambda v: is_int(v, 1), "an int >= 1"),
            "RM_THRESH": (3, lambda v: is_int(v, 1), "an int >= 1"),
        },
    },
    "OPTIMIZATION": ({}, lambda v: isinstance(v, Mapping), "a mapping of OPTIMIZATION keys"),
    # bands read off the labelling model's precision on the labelled source val split
    # (selftrain/calibration.py); when enabled they replace SCORE_THRESH / NEG_THRESH
    "CALIBRATE_BANDS": {
        "ENABLED": (False, is_bool, "a bool"),
        "POSITIVE_PRECISION": (0.8, lambda v: is_number(v) and 0 < v <= 1, "in (0, 1]"),
        "NEGATIVE_PRECISION": (0.4, lambda v: is_number(v) and 0 < v <= 1, "in (0, 1]"),
        "MATCH_IOU": (0.5, lambda v: is_number(v) and 0 < v <= 1, "in (0, 1]"),
    },
}


def resolve_self_train_config(block: Any) -> EasyDict:
    """SELF_TRAIN with defaults filled in; unknown keys and bad values are InputErrors."""
    if isinstance(block, Mapping) and block.get("INIT_PS") == "None":
        block = {**block, "INIT_PS": None}  # ST3D's YAML writes the string None
    st = resolve_keys(block, SELF_TRAIN_KEYS, "SELF_TRAIN")
    if len(st.NEG_THRESH) != len(st.SCORE_THRESH):
        raise InputError(f"SELF_TRAIN.NEG_THRESH={list(st.NEG_THRESH)} should have as many "
                         f"values as SCORE_THRESH={list(st.SCORE_THRESH)}")
    if any(n > s for n, s in zip(st.NEG_THRESH, st.SCORE_THRESH)):
        raise InputError(f"SELF_TRAIN.NEG_THRESH={list(st.NEG_THRESH)} should be <= "
                         f"SCORE_THRESH={list(st.SCORE_THRESH)}")
    voting = st.MEMORY_ENSEMBLE.MEMORY_VOTING
    if voting.IGNORE_THRESH > voting.RM_THRESH:
        raise InputError(f"MEMORY_VOTING.IGNORE_THRESH={voting.IGNORE_THRESH} should be <= "
                         f"RM_THRESH={voting.RM_THRESH}")
    if st.SRC.PSEUDO_BEAMS is not None:
        if not st.SRC.USE_DATA:
            raise InputError("SELF_TRAIN.SRC.PSEUDO_BEAMS thins the source batches of "
                             "SRC.USE_DATA, which is False: set SRC.USE_DATA True or drop it")
        parse_pseudo_beams(st.SRC.PSEUDO_BEAMS, "SELF_TRAIN.SRC.PSEUDO_BEAMS")  # fail early
    return st


BANDS_NAME = "bands.json"  # the calibrated bands of a run, reused when it resumes


def _stored_bands(path: Path, settings: Mapping[str, Any]) -> Optional[Dict[str, Any]]:
    """The bands saved in ``path`` if they were calibrated with ``settings``."""
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return stored if stored.get("settings") == dict(settings) else None


def calibrated_bands(cfg: Mapping[str, Any], model: Any, calibration: Mapping[str, Any],
                     path: Path, batch_size: int, workers: int, seed: int,
                     context: DistContext, progress: bool,
                     pretrained_ckpt: Optional[PathLike]) -> Dict[str, Any]:
    """The bands of ``model`` calibrated on the source's labelled val split (``DATA_CONFIG``'s
    test split), computed by the main process and saved in ``path``; a resumed run reuses them
    unless they were calibrated with other settings or another starting checkpoint."""
    if "DATA_CONFIG" not in cfg:
        raise InputError("SELF_TRAIN.CALIBRATE_BANDS needs the source's DATA_CONFIG (its "
                         "labelled val split)")
    settings = {**{key: calibration[key] for key in ("POSITIVE_PRECISION",
                                                     "NEGATIVE_PRECISION", "MATCH_IOU")},
                "checkpoint": None if pretrained_ckpt is None else str(pretrained_ckpt)}
    if context.is_main and _stored_bands(path, settings) is None:
        source, loader, _ = build_dataloader(cfg["DATA_CONFIG"], list(cfg["CLASS_NAMES"]),
                                             batch_size, training=False, workers=workers,
                                             seed=seed)
        bands = calibrate_bands(model, loader, source, list(cfg["CLASS_NAMES"]),
                                calibration["POSITIVE_PRECISION"],
                                calibration["NEGATIVE_PRECISION"], calibration["MATCH_IOU"],
                                context.device, progress)
        atomic_write_text(path, json.dumps({**bands, "settings": settings}, indent=2))
        LOGGER.info("pseudo-label bands calibrated on %s (%s): SCORE_THRESH %s, NEG_THRESH %s",
                    source.root, source.split, bands["SCORE_THRESH"], bands["NEG_THRESH"])
    barrier()
    bands = _stored_bands(path, settings)
    if bands is None:
        raise InputError(f"{path}: unreadable or stale calibrated bands; delete it to "
                         "calibrate again")
    return bands


@dataclass(frozen=True)
class SelfTrainResult:
    checkpoint: Path  # the last epoch's
    results: Optional[Dict[str, Any]]  # KITTI AP on the target's test split (rank 0), or None


def self_train(cfg: Mapping[str, Any], pretrained_ckpt: Optional[PathLike], output_dir: Path,
               options: TrainOptions, *, epochs: Optional[int] = None,
               evaluate_after: bool = True) -> SelfTrainResult:
    """Self-train ``cfg["MODEL"]`` from ``pretrained_ckpt`` on ``DATA_CONFIG_TAR``; resumes.
    ``epochs`` None: the self-training's NUM_EPOCHS."""
    context, workers, seed, progress = (options.context, options.workers, options.seed,
                                        options.progress)
    for key in ("CLASS_NAMES", "MODEL", "OPTIMIZATION", "DATA_CONFIG_TAR", "SELF_TRAIN"):
        if key not in cfg:
            raise InputError(f"self-training needs the top-level config key {key}")
    st = resolve_self_train_config(cfg["SELF_TRAIN"])
    optim_cfg = EasyDict({**cfg["OPTIMIZATION"], **st.OPTIMIZATION})
    per_process, epochs = resolve_batch_and_epochs(optim_cfg, context, options.batch_size,
                                                   epochs)
    output_dir = Path(output_dir)
    if context.is_main:
        claim_run_dir(output_dir, cfg, {
            "batch_size": per_process * context.world_size, "epochs": epochs, "seed": seed,
            "pretrained_ckpt": None if pretrained_ckpt is None else str(pretrained_ckpt)},
            SELF_TRAIN_SECTIONS)
    seed_everything(seed + context.rank)
    class_names = list(cfg["CLASS_NAMES"])
    target = build_target(cfg["DATA_CONFIG_TAR"], class_names, per_process, workers, seed,
                          dist=context.distributed)
    model = build_detector(cfg["MODEL"], len(class_names), target.labelled).to(context.device)
    if pretrained_ckpt is not None:
        load_weights(model, pretrained_ckpt)
    score_thresh, neg_thresh = list(st.SCORE_THRESH), list(st.NEG_THRESH)
    if st.CALIBRATE_BANDS.ENABLED:
        bands = calibrated_bands(cfg, model, st.CALIBRATE_BANDS, output_dir / BANDS_NAME,
                                 per_process, workers, seed, context, progress, pretrained_ckpt)
        score_thresh, neg_thresh = bands["SCORE_THRESH"], bands["NEG_THRESH"]
    ensemble = st.MEMORY_ENSEMBLE if st.MEMORY_ENSEMBLE.ENABLED else None
    hooks = [PseudoLabelHook(target.label, target.labelled, output_dir / "ps_label",
                             score_thresh, neg_thresh,
                             update_epochs(epochs, st.UPDATE_PSEUDO_LABEL,
                                           st.UPDATE_PSEUDO_LABEL_INTERVAL),
                             ensemble, st.INIT_PS, progress=progress and context.is_main)]
    if st.PROG_AUG.ENABLED:
        hooks.append(CurriculumHook(target.train.dataset, st.PROG_AUG.UPDATE_AUG,
                                    st.PROG_AUG.SCALE))
    if st.SRC.USE_DATA:
        if "DATA_CONFIG" not in cfg:
            raise InputError("SELF_TRAIN.SRC.USE_DATA needs the source's DATA_CONFIG")
        source, source_loader, _ = build_dataloader(cfg["DATA_CONFIG"], class_names,
                                                    per_process, training=True, workers=workers,
                                                    dist=context.distributed, seed=seed)
        if st.SRC.PSEUDO_BEAMS is not None:
            stage, beam_labels = parse_pseudo_beams(st.SRC.PSEUDO_BEAMS,
                                                    "SELF_TRAIN.SRC.PSEUDO_BEAMS")
            source_loader = low_beam_view(source_loader, source, stage, beam_labels, seed)
        hooks.append(SourceMixHook(source_loader, st.SRC.LOSS_WEIGHT, st.SRC.USE_GRAD, seed))
    trainer = build_trainer(model, target.train, optim_cfg, epochs, output_dir, options,
                            hooks=hooks, model_loss_weight=st.TAR.LOSS_WEIGHT)
    LOGGER.info("self-training from %s: %d target frames, %d iterations per epoch, %d epochs, "
                "pseudo labels at epochs %s, output %s", pretrained_ckpt,
                len(target.train.dataset), len(target.train), epochs, hooks[0].update_epochs,
                output_dir)
    trainer.train()
    ckpt = output_dir / "ckpt" / checkpoint_name(epochs)
    results = None
    if evaluate_after and context.is_main:
        results = evaluate(model, target.test, target.test.dataset, class_names,
                           output_dir / "eval" / ckpt.stem, context.device, progress)
    return SelfTrainResult(ckpt, results)
