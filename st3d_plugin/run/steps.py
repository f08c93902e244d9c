"""The built-in run steps, each declared once: what it needs, its config, what it reads, its cost
estimate, its header line and how it computes.

    source      the source model, trained once and shared by every row (pretraining ``source``)
    source_val  the source model on the source domain's own val split (no domain gap)
    direct      direct transfer: the source model on the target val split
    st3d        ST3D: self-training from the source model on the unlabelled target train split
    ld          LiDAR Distillation (pretraining ``lidar_distill``): progressive 64 -> ... ->
                target students, the source model as D0
    ld_st3d     LD + ST3D: the same self-training from the last LD student
    oracle      trained with target labels (the pseudo target's thinned scans, or the real
                target)
    sn          ST3D's statistical normalisation (pretraining ``sn``) on the source, evaluated on
                the target: for settings with a ``<prefix>sn.yaml`` config (cross-sensor)

Pretraining steps run the method registered under their name in :mod:`st3d_plugin.pretrain`,
so the ladder trains them exactly as ``st3d-ld train --pretrain NAME`` does.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Tuple

from st3d_plugin.config import apply_overrides, load_config
from st3d_plugin.distill.progressive import (LD_SECTIONS, plan_from_config, resolve_ld_config,
                                             train_student)
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.options import TrainOptions
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.pipeline import TRAINING_SECTIONS, load_weights, train_detector
from st3d_plugin.models.build import build_detector
from st3d_plugin.pretrain import PretrainJob, PretrainResult, get_method
from st3d_plugin.resources import config_dir
from st3d_plugin.run.data import Data
from st3d_plugin.run.presets import METRICS, RunPreset, Setting
from st3d_plugin.run.registry import Step, StepContext, get_step, register_step
from st3d_plugin.selftrain.loop import SELF_TRAIN_SECTIONS, self_train
from st3d_plugin.selftrain.target_dataset import build_target

ST3D_CONFIGS = config_dir("st3d")
EVAL_SECTIONS = ("CLASS_NAMES", "MODEL", "DATA_CONFIG_TAR")  # what evaluate_on_target reads


def config_file(setting: Setting, step: str) -> Path:
    """configs/st3d/<setting prefix><step leaf>.yaml"""
    return ST3D_CONFIGS / f"{setting.prefix}{get_step(step).leaf}.yaml"


def step_config(setting: Setting, step: str, data: Data, preset: RunPreset) -> Any:
    """The step's config: configs/st3d/<prefix><leaf>.yaml, the run's data and splits, the
    preset's SET and STEP_SET (a variant's base step's, then its own), and the target (a pseudo target's mode, or the real target)."""
    cfg = load_config(config_file(setting, step))
    values: Dict[str, Any] = {
        "DATA_CONFIG.DATA_PATH": str(data.source_root),
        "DATA_CONFIG.DATA_SPLIT.train": data.source_train,
        "DATA_CONFIG.DATA_SPLIT.test": data.val,
        "DATA_CONFIG_TAR.DATA_PATH": str(data.target_root),
        "DATA_CONFIG_TAR.DATA_SPLIT.test": data.val,
        "OPTIMIZATION.NUM_EPOCHS": preset.epochs["SOURCE"],
    }
    if step != "source":  # the source model does not depend on the target: shared
        if setting.mode is not None:
            values["DATA_CONFIG_TAR.PSEUDO_BEAMS.MODE"] = setting.mode
            values["LIDAR_DISTILL.TARGET_MODE"] = setting.mode
        else:
            values["LIDAR_DISTILL.TARGET_DATA_PATH"] = str(data.target_root)
    if "SELF_TRAIN" in cfg:  # only self-training reads the unlabelled target train split
        values["DATA_CONFIG_TAR.DATA_SPLIT.train"] = data.target_train
        values["SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS"] = preset.epochs["SELF_TRAIN"]
    # SELF_TRAIN keys reach the self-training steps; unknown keys stay errors (apply_overrides)
    values.update({key: value for key, value in preset.overrides.items()
                   if "SELF_TRAIN" in cfg or not key.startswith("SELF_TRAIN.")})
    base = get_step(step).variant_of  # a variant's base step's STEP_SET first, then its own
    for name in ((base,) if base else ()) + (step,):
        values.update(preset.step_overrides.get(name, {}))
    pairs = [text for key, value in values.items() for text in (key, json.dumps(value))]
    cfg = apply_overrides(cfg, pairs)
    source_scans = cfg.get("SELF_TRAIN", {}).get("SRC", {}).get("PSEUDO_BEAMS")
    if source_scans is not None and "LIDAR_DISTILL" in cfg:
        # self-training after LD mixes in the scans of LD's last stage, whatever the target
        ld = resolve_ld_config(cfg.LIDAR_DISTILL)
        source_scans.SOURCE_PROFILE = ld.SOURCE_PROFILE
        source_scans.MODE = plan_from_config(ld)[1][-1].name
    return cfg


def ap_row(results: Mapping[str, Any], class_name: str) -> Dict[str, float]:
    """A row's figures: AP R40 moderate per metric of METRICS."""
    return {label: float(results[class_name][metric]["R40"]["moderate"])
            for label, metric in METRICS}


def evaluate_on_target(cfg: Mapping[str, Any], ckpt: Path, output_dir: Path,
                       options: TrainOptions) -> Dict[str, Any]:
    """KITTI AP of ``ckpt`` on DATA_CONFIG_TAR's test split, exactly as self-training scores
    its result (pseudo targets thinned with ``options.seed``; batch size as given)."""
    class_names, device = list(cfg["CLASS_NAMES"]), options.context.device
    target = build_target(cfg["DATA_CONFIG_TAR"], class_names, options.batch_size,
                          options.workers, options.seed)
    model = build_detector(cfg["MODEL"], len(class_names), target.labelled).to(device)
    load_weights(model, ckpt)
    return evaluate(model, target.test, target.test.dataset, class_names, output_dir, device,
                    options.progress)


def ld_config(cfg: Any, teacher: str, epochs: int, stage_epochs: int) -> Any:
    """LD from the given teacher D0 (trained ``epochs``), ``stage_epochs`` per student."""
    cfg = copy.deepcopy(cfg)
    cfg.LIDAR_DISTILL.TEACHER_CKPT = teacher
    _, stages = plan_from_config(resolve_ld_config(cfg.LIDAR_DISTILL))
    cfg.LIDAR_DISTILL.STAGE_EPOCHS = [epochs] + [stage_epochs] * len(stages)
    return cfg


# -- cost and header helpers ---------------------------------------------------------------
def _counts(run: StepContext) -> Dict[str, int]:
    return run.data.counts


def _infer_s(run: StepContext) -> float:
    return _counts(run)["VAL"] * run.preset.cost["INFER"]


def _target(run: StepContext) -> str:
    mode = run.setting.mode
    return f"the {mode} pseudo target" if mode else "the target"


def _pretrain(run: StepContext, method: str, cfg: Any, out_dir: Path) -> PretrainResult:
    """The registered pretraining ``method``, as ``st3d-ld train --pretrain`` runs it."""
    return get_method(method)(PretrainJob(cfg, out_dir, run.options()))


def _evaluated(run: StepContext, cfg: Any, ckpt: str, out_dir: Path) -> Dict[str, Any]:
    results = evaluate_on_target(cfg, Path(ckpt), out_dir / "eval", run.options())
    return {"ap": ap_row(results, cfg.CLASS_NAMES[0]), "results": results}


# -- source ---------------------------------------------------------------------------------
def _source_estimate(run: StepContext) -> float:
    return _counts(run)["SOURCE_TRAIN"] * run.preset.epochs["SOURCE"] * run.preset.cost["TRAIN"]


def _source_compute(run: StepContext, cfg: Any, out_dir: Path,
                    checkpoints: Mapping[str, str]) -> Dict[str, Any]:
    return {"checkpoint": str(_pretrain(run, "source", cfg, out_dir).checkpoint)}


register_step(Step(
    "source", "source model", (), "source_only", TRAINING_SECTIONS, _source_estimate,
    lambda run: f"train the source model, {_counts(run)['SOURCE_TRAIN']} frames x "
                f"{run.preset.epochs['SOURCE']} epochs",
    _source_compute, row=False))


# -- source_val, direct ---------------------------------------------------------------------
def _source_as_target(run: StepContext, cfg: Any, checkpoints: Mapping[str, str]) -> Any:
    cfg.DATA_CONFIG_TAR = copy.deepcopy(cfg.DATA_CONFIG)  # the source split: no pseudo beams
    return cfg


def _evaluate_source(run: StepContext, cfg: Any, out_dir: Path,
                     checkpoints: Mapping[str, str]) -> Dict[str, Any]:
    return _evaluated(run, cfg, checkpoints["source"], out_dir)


register_step(Step(
    "source_val", "source model on source val", ("source",), "source_only", EVAL_SECTIONS,
    _infer_s, lambda run: f"evaluate the source model on {_counts(run)['VAL']} val frames of "
                          "the source",
    _evaluate_source, configure=_source_as_target))
register_step(Step(
    "direct", "direct transfer", ("source",), "source_only", EVAL_SECTIONS, _infer_s,
    lambda run: f"evaluate the source model on {_counts(run)['VAL']} val frames of "
                f"{_target(run)}",
    _evaluate_source))


# -- st3d, ld_st3d --------------------------------------------------------------------------
def _self_train_estimate(run: StepContext) -> float:
    tar, epochs, cost = _counts(run)["TARGET_TRAIN"], run.preset.epochs["SELF_TRAIN"], \
        run.preset.cost
    labelling = tar * (epochs + 1) // 2 * cost["INFER"]
    return tar * epochs * cost["TRAIN"] + labelling + _infer_s(run)


def _self_train_step(name: str, label: str, start: str, leaf: str, start_text: str) -> Step:
    def compute(run: StepContext, cfg: Any, out_dir: Path,
                checkpoints: Mapping[str, str]) -> Dict[str, Any]:
        result = self_train(cfg, checkpoints[start], out_dir, run.options())
        return {"checkpoint": str(result.checkpoint),
                "ap": ap_row(result.results, cfg.CLASS_NAMES[0]), "results": result.results}

    return Step(name, label, (start,), leaf, SELF_TRAIN_SECTIONS, _self_train_estimate,
                lambda run: f"self-train from {start_text} on {_counts(run)['TARGET_TRAIN']} "
                            f"unlabelled frames of {_target(run)} x "
                            f"{run.preset.epochs['SELF_TRAIN']} epochs, then evaluate",
                compute)


register_step(_self_train_step("st3d", "ST3D", "source", "st3d", "the source model"))


# -- ld -------------------------------------------------------------------------------------
def _ld_estimate(run: StepContext) -> float:
    counts, cost = _counts(run), run.preset.cost
    stage = counts["SOURCE_TRAIN"] * run.preset.epochs["LD_STAGE"] * cost["DISTILL"] + \
        _infer_s(run)
    return stage * len(run.stages()) + _infer_s(run)


def _ld_configure(run: StepContext, cfg: Any, checkpoints: Mapping[str, str]) -> Any:
    return ld_config(cfg, checkpoints["source"], run.preset.epochs["SOURCE"],
                     run.preset.epochs["LD_STAGE"])


def _staged(run: StepContext, method: str, cfg: Any, out_dir: Path) -> Dict[str, Any]:
    """A multi-stage pretraining's result: its last stage's AP on the target, every stage's."""
    checkpoint = _pretrain(run, method, cfg, out_dir).checkpoint
    records = json.loads((out_dir / "summary.json").read_text())["stages"]
    car = cfg.CLASS_NAMES[0]
    return {"checkpoint": str(checkpoint), "ap": ap_row(records[-1]["results"], car),
            "results": records[-1]["results"],
            "stages": [{"stage": rec["stage"], "ap": ap_row(rec["results"], car)}
                       for rec in records]}


register_step(Step(
    "ld", "LD", ("source",), "ld", LD_SECTIONS, _ld_estimate,
    lambda run: f"LiDAR Distillation 64 -> {' -> '.join(st.name for st in run.stages())}, "
                f"{_counts(run)['SOURCE_TRAIN']} frames x {run.preset.epochs['LD_STAGE']} "
                "epochs per stage, each stage evaluated",
    lambda run, cfg, out_dir, checkpoints: _staged(run, "lidar_distill", cfg, out_dir),
    configure=_ld_configure))
register_step(_self_train_step("ld_st3d", "LD + ST3D", "ld", "ld_st3d", "the LD student"))


# -- oracle ---------------------------------------------------------------------------------
def _oracle_estimate(run: StepContext) -> float:
    counts = _counts(run)
    return counts["SOURCE_TRAIN"] * run.preset.epochs["ORACLE"] * run.preset.cost["TRAIN"] + \
        _infer_s(run)


def _oracle_configure(run: StepContext, cfg: Any, checkpoints: Mapping[str, str]) -> Any:
    """A real target: its own labelled frames, as many as the source model had, in the frame
    DATA_CONFIG_TAR scores in (its SHIFT_COOR). A pseudo
    target: the source's labelled frames thinned to the target's mode (the paper's density
    alignment): ``LIDAR_DISTILL.STAGES`` names that one scan, without mimic or teacher."""
    cfg.OPTIMIZATION.NUM_EPOCHS = run.preset.epochs["ORACLE"]
    if run.setting.mode is None:
        cfg.DATA_CONFIG.DATA_PATH = str(run.data.target_root)
        cfg.DATA_CONFIG.DATA_SPLIT.train = run.data.oracle_train
        shift = cfg.get("DATA_CONFIG_TAR", {}).get("SHIFT_COOR")
        if shift is not None:  # trained in the frame it is scored in
            cfg.DATA_CONFIG.SHIFT_COOR = list(shift)
        return cfg
    ld = cfg.LIDAR_DISTILL
    ld.TARGET_MODE, ld.STAGES, ld.USE_MIMIC = None, [run.setting.mode], False
    for unread in ("DISTILL", "STAGE_EPOCHS", "TEACHER_CKPT", "INIT_STUDENT_FROM_TEACHER"):
        ld.pop(unread, None)  # no teacher: tuning these keeps the oracle
    return cfg


def _oracle_compute(run: StepContext, cfg: Any, out_dir: Path,
                    checkpoints: Mapping[str, str]) -> Dict[str, Any]:
    """The ordinary detector training, on the pseudo target's thinned scans or the target's
    own, then scored like every row."""
    options, epochs = run.options(), cfg.OPTIMIZATION.NUM_EPOCHS
    if run.setting.mode is None:
        train_detector(cfg, out_dir, options)
    else:
        ld = resolve_ld_config(cfg.LIDAR_DISTILL)
        _, (stage,) = plan_from_config(ld)
        train_student(cfg, ld, out_dir, stage, None, None, None, epochs, options)
    ckpt = str(out_dir / "ckpt" / checkpoint_name(epochs))
    return {"checkpoint": ckpt, **_evaluated(run, cfg, ckpt, out_dir)}


register_step(Step(
    "oracle", "oracle (target labels)", (), "source_only", LD_SECTIONS + EVAL_SECTIONS,
    _oracle_estimate,
    lambda run: f"train with {_target(run)}'s labels, {_counts(run)['SOURCE_TRAIN']} frames x "
                f"{run.preset.epochs['ORACLE']} epochs, then evaluate",
    _oracle_compute, configure=_oracle_configure))


# -- pretraining methods as rows ------------------------------------------------------------
def pretrain_step(method: str, label: str, leaf: str, reads: Tuple[str, ...] = ()) -> Step:
    """A row for the pretraining ``method`` of the pretraining registry: trained on the source
    with configs/st3d/<prefix><leaf>.yaml (the source model's epochs), evaluated on the target
    like direct transfer; ``reads``: the config sections the method reads beyond a training's."""
    def compute(run: StepContext, cfg: Any, out_dir: Path,
                checkpoints: Mapping[str, str]) -> Dict[str, Any]:
        ckpt = str(_pretrain(run, method, cfg, out_dir).checkpoint)
        return {"checkpoint": ckpt, **_evaluated(run, cfg, ckpt, out_dir)}

    return Step(method, label, (), leaf, TRAINING_SECTIONS + EVAL_SECTIONS + tuple(reads),
                lambda run: _source_estimate(run) + _infer_s(run),
                lambda run: f"pretrain with {method} on the source, "
                            f"{_counts(run)['SOURCE_TRAIN']} frames x "
                            f"{run.preset.epochs['SOURCE']} epochs, then evaluate on "
                            f"{_target(run)}",
                compute)


register_step(pretrain_step("sn", "SN", "sn", reads=("SN",)))
