"""The main job (``st3d-ld run``) and the benchmark ladder: which pretraining, which target, one
table.

A run preset (configs/run/NAME.yaml) names the settings (targets), methods, seeds, frame
subsets and epochs. For each setting and seed the steps are::

    source      the source model, trained once and shared by every row below
    source_val  the source model on the source domain's own val split (no domain gap)
    direct      direct transfer: the source model on the target val split
    ld          LiDAR Distillation: progressive 64 -> ... -> target students, the source model
                as D0
    st3d        ST3D: self-training from the source model on the unlabelled target train split
    ld_st3d     LD + ST3D: the same self-training from the last LD student
    oracle      trained with target labels (the pseudo target's thinned scans, or the real
                target)

Each step is computed in ``OUTPUT/steps/<step>-<identity>/``, its identity a digest of what it
computes from: the config sections it reads, fully resolved (bases merged, the preset's SET and
STEP_SET applied, paths to the data and checkpoints replaced by their roles), its seed, the batch
size, the simulated data's definition and the identities of the steps it needs. The folder holds
``definition.json`` from the start and ``result.json``, written atomically, once complete. A rerun
reuses every step whose identity is unchanged (shared across settings, seeds' tables and
presets alike), re-runs exactly the steps whose inputs changed, each in a new folder, and logs
which and why (the keys that differ from the result linked before); a step cut short resumes
from its checkpoints (the trainers' own resume). ``OUTPUT/<preset>/<setting>/seed_<s>/<step>``
links to the folder the table used. Code changes are not part of the identity: after an update
that changes results, use another ``--output``.
Every row but source_val is evaluated on the same target val split (KITTI AP, R40, moderate, Car IoU 0.7): for a
pseudo target (``16*`` etc.) the source val split thinned with the run's seed, as
``DATA_CONFIG_TAR.PSEUDO_BEAMS`` and the LD stage evaluation both do.
"""
from __future__ import annotations

import copy
import json
import os
import resource
import statistics
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
import yaml

from st3d_plugin.config import apply_overrides, load_config, override_pairs, read_yaml_mapping
from st3d_plugin.distill.progressive import (LD_SECTIONS, RunOptions, plan_from_config,
                                             resolve_ld_config, run_progressive)
from st3d_plugin.engine.checkpoint import checkpoint_name
from st3d_plugin.engine.distributed import DistContext
from st3d_plugin.engine.evaluation import evaluate
from st3d_plugin.engine.pipeline import TRAINING_SECTIONS, load_weights, train_detector
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import PathLike, atomic_write_text
from st3d_plugin.identity import describe, differences, digest, plain
from st3d_plugin.models.build import build_detector
from st3d_plugin.selftrain.loop import SELF_TRAIN_SECTIONS, self_train
from st3d_plugin.selftrain.target_dataset import build_target
from st3d_plugin.sim.presets import MANIFEST, ensure_preset, preset_frames, preset_root
from st3d_plugin.resources import config_dir

RUN_PRESET_DIR = config_dir("run")
ST3D_CONFIGS = config_dir("st3d")
RESULT = "result.json"
DEFINITION = "definition.json"  # written when a step starts: what its folder is computed from
STEPS_DIR = "steps"  # OUTPUT/steps/<step>-<identity>/: every preset's and setting's steps
METRICS = (("AP_BEV", "bev"), ("AP_3D", "3d"))  # R40, moderate, the class's official IoU


@dataclass(frozen=True)
class Setting:
    """A source -> target pair: the simulated preset, the target's pseudo mode (None: the
    preset's real target domain) and the config family (configs/st3d/<prefix>*.yaml)."""

    sim_preset: str
    mode: Optional[str]
    prefix: str
    title: str


SETTINGS: Dict[str, Setting] = {
    "kitti_32": Setting("kitti_like", "32", "", "KITTI-like 64 -> 32"),
    "kitti_32s": Setting("kitti_like", "32*", "", "KITTI-like 64 -> 32*"),
    "kitti_16": Setting("kitti_like", "16", "", "KITTI-like 64 -> 16"),
    "kitti_16s": Setting("kitti_like", "16*", "", "KITTI-like 64 -> 16*"),
    "cross": Setting("waymo_to_nuscenes", None, "cross_",
                     "Waymo-like 64 -> nuScenes-like 32 (cross-sensor)"),
}
EVAL_SECTIONS = ("CLASS_NAMES", "MODEL", "DATA_CONFIG_TAR")  # what evaluate_on_target reads
# step: (what it needs first, its config leaf, its row label in the table, the config sections
# its computation reads: only those enter its identity, so that tuning LIDAR_DISTILL.DISTILL
# re-runs LD and what starts from it, not the source model)
STEPS: Dict[str, Tuple[Tuple[str, ...], str, str, Tuple[str, ...]]] = {
    "source": ((), "source_only", "source model", TRAINING_SECTIONS),
    "source_val": (("source",), "source_only", "source model on source val", EVAL_SECTIONS),
    "direct": (("source",), "source_only", "direct transfer", EVAL_SECTIONS),
    "st3d": (("source",), "st3d", "ST3D", SELF_TRAIN_SECTIONS),
    "ld": (("source",), "ld", "LD", LD_SECTIONS),
    "ld_st3d": (("ld",), "ld_st3d", "LD + ST3D", SELF_TRAIN_SECTIONS),
    # a pseudo target's oracle is one LD stage (LD_SECTIONS), a real one a plain training
    "oracle": (("source",), "source_only", "oracle (target labels)",
               LD_SECTIONS + EVAL_SECTIONS),
}
METHODS = ("source_val", "direct", "st3d", "ld", "ld_st3d", "oracle")
FRAME_KEYS = ("SOURCE_TRAIN", "TARGET_TRAIN", "VAL")
EPOCH_KEYS = ("SOURCE", "LD_STAGE", "SELF_TRAIN", "ORACLE")
COST_KEYS = ("TRAIN", "DISTILL", "INFER")
PRESET_KEYS = ("DESCRIPTION", "SIM_SIZE", "SETTINGS", "METHODS", "SEEDS", "FRAMES", "EPOCHS",
               "BATCH_SIZE", "SET", "STEP_SET", "COST")


def _is_int(value: Any, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


@dataclass(frozen=True)
class RunPreset:
    """configs/run/NAME.yaml, checked."""

    name: str
    description: str
    sim_size: str
    settings: Tuple[str, ...]
    methods: Tuple[str, ...]
    seeds: Tuple[int, ...]
    frames: Dict[str, Optional[int]]  # FRAME_KEYS -> first N frames of the split (None: all)
    epochs: Dict[str, int]  # EPOCH_KEYS -> epochs
    batch_size: int
    overrides: Dict[str, Any]  # dotted config key -> value, applied to every step's config
    step_overrides: Dict[str, Dict[str, Any]]  # step -> overrides for that step only (after SET)
    cost: Dict[str, float]  # COST_KEYS -> seconds per frame on 2 free cores (estimates only)


def available_run_presets() -> List[str]:
    return sorted(p.stem for p in RUN_PRESET_DIR.glob("*.yaml"))


def _mapping(raw: Mapping, key: str, keys: Sequence[str], check: Callable[[Any], bool],
             wanted: str, where: Path) -> Dict[str, Any]:
    block = raw.get(key)
    if not isinstance(block, Mapping) or set(block) != set(keys):
        raise InputError(f"{where}: {key} should map exactly {list(keys)}, got {block!r}")
    for name, value in block.items():
        if not check(value):
            raise InputError(f"{where}: {key}.{name}={value!r} should be {wanted}")
    return dict(block)


def _names(raw: Mapping, key: str, known: Sequence[str], where: Path) -> Tuple[str, ...]:
    values = raw.get(key)
    if not isinstance(values, list) or not values or any(v not in known for v in values):
        raise InputError(f"{where}: {key}={values!r} should be a non-empty list out of "
                         f"{list(known)}")
    return tuple(values)


def load_run_preset(name: str) -> RunPreset:
    """The run preset ``name`` from configs/run/; unknown keys and bad values are InputErrors."""
    path = RUN_PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        raise InputError(f"--preset {name!r}: unknown run preset; known: "
                         f"{available_run_presets()}")
    raw = read_yaml_mapping(path, "a run preset")
    if set(raw) - set(PRESET_KEYS):
        raise InputError(f"{path}: a run preset is a mapping of {list(PRESET_KEYS)}")
    seeds = raw.get("SEEDS")
    if not isinstance(seeds, list) or not seeds or not all(_is_int(s, 0) for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise InputError(f"{path}: SEEDS={seeds!r} should be a non-empty list of distinct "
                         "integers >= 0")
    if not _is_int(raw.get("BATCH_SIZE"), 1):
        raise InputError(f"{path}: BATCH_SIZE={raw.get('BATCH_SIZE')!r} should be an int >= 1")
    overrides = raw.get("SET") or {}
    if not isinstance(overrides, Mapping):
        raise InputError(f"{path}: SET should map dotted config keys to values")
    step_overrides = raw.get("STEP_SET") or {}
    if not isinstance(step_overrides, Mapping) or set(step_overrides) - set(STEPS) or not all(
            isinstance(v, Mapping) for v in step_overrides.values()):
        raise InputError(f"{path}: STEP_SET should map step names out of {list(STEPS)} to "
                         "mappings of dotted config keys to values")
    return RunPreset(
        name=name, description=str(raw.get("DESCRIPTION", name)),
        sim_size=str(raw.get("SIM_SIZE", "default")),
        settings=_names(raw, "SETTINGS", tuple(SETTINGS), path),
        methods=_names(raw, "METHODS", METHODS, path), seeds=tuple(seeds),
        frames=_mapping(raw, "FRAMES", FRAME_KEYS, lambda v: v is None or _is_int(v, 1),
                        "an int >= 1 or null (every frame)", path),
        epochs=_mapping(raw, "EPOCHS", EPOCH_KEYS, lambda v: _is_int(v, 1), "an int >= 1",
                        path),
        batch_size=raw["BATCH_SIZE"], overrides=dict(overrides),
        step_overrides={step: dict(v) for step, v in step_overrides.items()},
        cost=_mapping(raw, "COST", COST_KEYS,
                      lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
                      and v > 0, "seconds per frame > 0", path))


def with_options(preset: RunPreset, settings: Optional[Sequence[str]] = None,
                 seeds: Optional[int] = None, methods: Optional[Sequence[str]] = None,
                 overrides: Optional[Sequence[str]] = None) -> RunPreset:
    """The preset with ``--setting``, ``--seeds N`` (its first N seeds, or 0..N-1),
    ``--methods`` and ``--set KEY VALUE ...`` (added to its SET; values read as YAML) applied;
    steps whose inputs these leave unchanged are reused, the others re-run."""
    out = preset
    if overrides:
        extra = {}
        for key, text in override_pairs(overrides):
            try:
                extra[key] = yaml.safe_load(text)
            except yaml.YAMLError as error:
                raise InputError(f"--set {key} {text!r}: not a YAML value ({error})") from None
        out = replace(out, overrides={**out.overrides, **extra})
    if methods:
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise InputError(f"--methods {unknown}: unknown; known: {list(METHODS)}")
        out = replace(out, methods=tuple(methods))
    if settings:
        unknown = [s for s in settings if s not in SETTINGS]
        if unknown:
            raise InputError(f"--setting {unknown}: unknown; known: {list(SETTINGS)}")
        out = replace(out, settings=tuple(settings))
    if seeds is not None:
        if seeds < 1:
            raise InputError(f"--seeds={seeds} should be >= 1")
        listed = list(preset.seeds)
        extra = [s for s in range(max(listed) + 1 + seeds) if s not in listed]
        out = replace(out, seeds=tuple((listed + extra)[:seeds]))
    return out


def subset_split(root: Path, split: str, count: Optional[int]) -> str:
    """The split of the first ``count`` frames of ``split`` (written once as
    ImageSets/<split>_first<count>.txt beside it); ``split`` itself when it has no more."""
    frames = (root / "ImageSets" / f"{split}.txt").read_text().split()
    if count is None or count >= len(frames):
        return split
    name = f"{split}_first{count}"
    path = root / "ImageSets" / f"{name}.txt"
    text = "\n".join(frames[:count]) + "\n"
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)
    return name


@dataclass(frozen=True)
class Data:
    """Where a setting's frames are and which splits each role uses."""

    source_root: Path
    target_root: Path
    source_train: str
    target_train: str
    val: str
    counts: Dict[str, int]  # FRAME_KEYS -> frames used
    # a real target's oracle trains on as many target frames as the source model had
    oracle_train: str
    identity: str  # digest of the simulated preset's manifest: the frames' definition


def prepare_data(setting: Setting, preset: RunPreset, data_dir: Optional[PathLike],
                 workers: int, progress: bool) -> Data:
    """Simulate (or reuse) the setting's preset and write the frame subsets."""
    roots = ensure_preset(setting.sim_preset, preset.sim_size, data_dir, workers=workers,
                          progress=progress)
    source = roots["source"]
    target = roots.get("target", source)
    sizes = preset_frames(setting.sim_preset, preset.sim_size)
    frames = preset.frames
    val = subset_split(target, "val", frames["VAL"])
    if target != source:
        subset_split(source, "val", frames["VAL"])  # the LD runner reads the name from both
    counts = {key: min(frames[key] or sizes[split], sizes[split])
              for key, split in zip(FRAME_KEYS, ("train", "train", "val"))}
    manifest = preset_root(setting.sim_preset, preset.sim_size, data_dir) / MANIFEST
    return Data(source, target, subset_split(source, "train", frames["SOURCE_TRAIN"]),
                subset_split(target, "train", frames["TARGET_TRAIN"]), val, counts,
                subset_split(target, "train", frames["SOURCE_TRAIN"]),
                digest(json.loads(manifest.read_text())))


def step_config(setting: Setting, step: str, data: Data, preset: RunPreset) -> Any:
    """The step's config: configs/st3d/<prefix><leaf>.yaml, the run's data and splits, the
    preset's SET and STEP_SET, and the target (a pseudo target's mode, or the real target)."""
    cfg = load_config(ST3D_CONFIGS / f"{setting.prefix}{STEPS[step][1]}.yaml")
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
    values.update(preset.step_overrides.get(step, {}))
    pairs = [text for key, value in values.items() for text in (key, json.dumps(value))]
    return apply_overrides(cfg, pairs)


def _ap_row(results: Mapping[str, Any], class_name: str) -> Dict[str, float]:
    return {label: float(results[class_name][metric]["R40"]["moderate"])
            for label, metric in METRICS}


def evaluate_on_target(cfg: Mapping[str, Any], ckpt: Path, output_dir: Path,
                       context: DistContext, batch_size: int, workers: int, seed: int,
                       progress: bool) -> Dict[str, Any]:
    """KITTI AP of ``ckpt`` on DATA_CONFIG_TAR's test split, exactly as self-training scores
    its result (pseudo targets thinned with ``seed``)."""
    class_names = list(cfg["CLASS_NAMES"])
    target = build_target(cfg["DATA_CONFIG_TAR"], class_names, batch_size, workers, seed)
    model = build_detector(cfg["MODEL"], len(class_names), target.labelled).to(context.device)
    load_weights(model, ckpt)
    return evaluate(model, target.test, target.test.dataset, class_names, output_dir,
                    context.device, progress)


@dataclass(frozen=True)
class RunContext:
    preset: RunPreset
    output: Path
    context: DistContext
    workers: int
    progress: bool
    announce: Callable[[str], None]


def _ld_config(cfg: Any, teacher: str, epochs: int, stage_epochs: int) -> Any:
    cfg = copy.deepcopy(cfg)
    cfg.LIDAR_DISTILL.TEACHER_CKPT = teacher
    _, stages = plan_from_config(resolve_ld_config(cfg.LIDAR_DISTILL))
    cfg.LIDAR_DISTILL.STAGE_EPOCHS = [epochs] + [stage_epochs] * len(stages)
    return cfg


class SettingRun:
    """The steps of one setting and seed. A step's folder is named by its identity (a digest of
    the config sections it reads, fully resolved, its seed, batch size, data and the identities
    of the steps it needs): a result there is reused, anything else is computed in a new folder,
    and ``OUTPUT/<preset>/<setting>/seed_<s>/<step>`` links to the folder the table used."""

    def __init__(self, run: RunContext, name: str, seed: int, data: Data) -> None:
        self.run = run
        self.name = name
        self.setting = SETTINGS[name]
        self.seed = seed
        self.data = data
        self.root = run.output / run.preset.name / name / f"seed_{seed}"
        self.results: Dict[str, Dict[str, Any]] = {}
        self._identities: Dict[str, str] = {}

    def estimate_s(self, step: str) -> float:
        """Seconds the step should take on 2 free cores, from the preset's COST."""
        cost, epochs, counts = self.run.preset.cost, self.run.preset.epochs, self.data.counts
        src, tar, val = counts["SOURCE_TRAIN"], counts["TARGET_TRAIN"], counts["VAL"]
        if step == "source":
            return src * epochs["SOURCE"] * cost["TRAIN"]
        if step in ("direct", "source_val"):
            return val * cost["INFER"]
        if step in ("st3d", "ld_st3d"):
            labelling = tar * (epochs["SELF_TRAIN"] + 1) // 2 * cost["INFER"]
            return tar * epochs["SELF_TRAIN"] * cost["TRAIN"] + labelling + val * cost["INFER"]
        if step == "ld":
            stages = len(self._stages())
            return (src * epochs["LD_STAGE"] * cost["DISTILL"] + val * cost["INFER"]) * stages \
                + val * cost["INFER"]
        return src * epochs["ORACLE"] * cost["TRAIN"] + val * cost["INFER"]

    def _stages(self) -> Tuple[Any, ...]:
        cfg = step_config(self.setting, "ld", self.data, self.run.preset)
        return plan_from_config(resolve_ld_config(cfg.LIDAR_DISTILL))[1]

    def step_config(self, step: str, checkpoints: Mapping[str, str]) -> Any:
        """The config the step computes with, ``checkpoints`` giving the checkpoint of each
        step it needs (their paths, or placeholders when only the identity is wanted)."""
        preset = self.run.preset
        cfg = step_config(self.setting, step, self.data, preset)
        if step == "source_val":  # the source split as the "target": no pseudo beams
            cfg.DATA_CONFIG_TAR = copy.deepcopy(cfg.DATA_CONFIG)
        elif step == "ld":
            cfg = _ld_config(cfg, checkpoints["source"], preset.epochs["SOURCE"],
                             preset.epochs["LD_STAGE"])
        elif step == "oracle" and self.setting.mode is None:
            cfg.DATA_CONFIG.DATA_PATH = str(self.data.target_root)
            cfg.DATA_CONFIG.DATA_SPLIT.train = self.data.oracle_train
            cfg.OPTIMIZATION.NUM_EPOCHS = preset.epochs["ORACLE"]
        elif step == "oracle":
            cfg = self._oracle_config(cfg, checkpoints["source"])
        return cfg

    def definition(self, step: str) -> Dict[str, Any]:
        """What the step computes from, with data and checkpoints as identities, not paths."""
        needs = STEPS[step][0]
        cfg = plain(self.step_config(step, {need: f"<{need} checkpoint>" for need in needs}))
        roots = {str(self.data.source_root): "<source data>",
                 str(self.data.target_root): "<target data>"}
        sections = {key: _replace_strings(cfg[key], roots) for key in STEPS[step][3]
                    if key in cfg}
        return {"step": step, "seed": self.seed, "batch_size": self.run.preset.batch_size,
                "data": self.data.identity, "config": sections,
                "needs": {need: self.identity(need) for need in needs}}

    def identity(self, step: str) -> str:
        if step not in self._identities:
            self._identities[step] = digest(self.definition(step))
        return self._identities[step]

    def folder(self, step: str) -> Path:
        return self.run.output / STEPS_DIR / f"{step}-{self.identity(step)[:16]}"

    def _why(self, step: str, definition: Mapping[str, Any]) -> str:
        """Why the step is computed: new, or how it differs from the result linked before."""
        link = self.root / step
        previous = link / DEFINITION if link.is_symlink() else None
        if previous is None or not previous.is_file():
            return "no earlier result"
        try:
            old = json.loads(previous.read_text())
        except json.JSONDecodeError:
            return f"the earlier definition {previous} is unreadable"
        return "changed since the earlier result: " + describe(differences(old, definition))

    def get(self, step: str) -> Dict[str, Any]:
        """The step's result, computed (after what it needs) unless already on disk."""
        if step in self.results:
            return self.results[step]
        for need in STEPS[step][0]:
            self.get(need)
        out_dir, definition = self.folder(step), self.definition(step)
        path = out_dir / RESULT
        label = f"{self.name} seed {self.seed}: {STEPS[step][2]}"
        if path.is_file():
            stored = json.loads(path.read_text())
            if stored.get("definition") != definition:
                raise InputError(f"{path}: holds a result of another definition "
                                 f"({describe(differences(stored.get('definition'), definition))}"
                                 f"); delete {out_dir}")
            self.run.announce(f"== {label}: done earlier ({_clock(stored['wall_s'])}), reused "
                              f"({out_dir})")
        else:
            self.run.announce(f"== {label}: {self._what(step)} (estimated "
                              f"~{_clock(self.estimate_s(step))} on 2 free cores) in {out_dir}: "
                              f"{self._why(step, definition)}")
            _start_definition(out_dir, definition)
            start, cpu = time.monotonic(), _cpu_s()
            stored = {"definition": definition, **self._compute(step, out_dir)}
            stored["wall_s"] = round(time.monotonic() - start, 1)
            stored["cpu_s"] = round(_cpu_s() - cpu, 1)
            atomic_write_text(path, json.dumps(stored, indent=2, sort_keys=True) + "\n")
        _link(self.root / step, out_dir)
        self.results[step] = stored
        return stored

    def _what(self, step: str) -> str:
        counts, epochs = self.data.counts, self.run.preset.epochs
        target = f"the {self.setting.mode} pseudo target" if self.setting.mode else "the target"
        if step == "source":
            return (f"train the source model, {counts['SOURCE_TRAIN']} frames x "
                    f"{epochs['SOURCE']} epochs")
        if step == "direct":
            return f"evaluate the source model on {counts['VAL']} val frames of {target}"
        if step == "source_val":
            return f"evaluate the source model on {counts['VAL']} val frames of the source"
        if step in ("st3d", "ld_st3d"):
            start = "the source model" if step == "st3d" else "the LD student"
            return (f"self-train from {start} on {counts['TARGET_TRAIN']} unlabelled frames of "
                    f"{target} x {epochs['SELF_TRAIN']} epochs, then evaluate")
        if step == "ld":
            names = " -> ".join(st.name for st in self._stages())
            return (f"LiDAR Distillation 64 -> {names}, {counts['SOURCE_TRAIN']} frames x "
                    f"{epochs['LD_STAGE']} epochs per stage, each stage evaluated")
        return (f"train with {target}'s labels, {counts['SOURCE_TRAIN']} frames x "
                f"{epochs['ORACLE']} epochs, then evaluate")

    def _options(self) -> Dict[str, Any]:
        return {"batch_size": self.run.preset.batch_size, "workers": self.run.workers,
                "seed": self.seed, "progress": self.run.progress}

    def _compute(self, step: str, out_dir: Path) -> Dict[str, Any]:
        run, opts = self.run, self._options()
        checkpoints = {need: self.results[need]["checkpoint"] for need in STEPS[step][0]}
        cfg = self.step_config(step, checkpoints)
        car = cfg.CLASS_NAMES[0]
        if step == "source":
            trainer = train_detector(cfg, out_dir, run.context, max_ckpt_save_num=1, **opts)
            return {"checkpoint": str(out_dir / "ckpt" / checkpoint_name(trainer.epoch))}
        if step in ("direct", "source_val"):
            results = evaluate_on_target(cfg, Path(checkpoints["source"]), out_dir / "eval",
                                         run.context, opts["batch_size"], opts["workers"],
                                         self.seed, opts["progress"])
            return {"ap": _ap_row(results, car), "results": results}
        if step == "oracle" and self.setting.mode is None:  # a real target: its own labels
            trainer = train_detector(cfg, out_dir, run.context, max_ckpt_save_num=1, **opts)
            ckpt = out_dir / "ckpt" / checkpoint_name(trainer.epoch)
            results = evaluate_on_target(cfg, ckpt, out_dir / "eval", run.context,
                                         opts["batch_size"], opts["workers"], self.seed,
                                         opts["progress"])
            return {"checkpoint": str(ckpt), "ap": _ap_row(results, car), "results": results}
        if step in ("st3d", "ld_st3d"):
            start = checkpoints["source" if step == "st3d" else "ld"]
            result = self_train(cfg, start, out_dir, run.context, max_ckpt_save_num=1, **opts)
            return {"checkpoint": str(result.checkpoint), "ap": _ap_row(result.results, car),
                    "results": result.results}
        done = run_progressive(cfg, out_dir, RunOptions(  # LD, and a pseudo target's oracle
            run.context, opts["batch_size"], opts["workers"], opts["seed"], None, 1,
            opts["progress"]))
        results = done.records[-1]["results"]
        return {"checkpoint": str(done.final_checkpoint), "ap": _ap_row(results, car),
                "results": results,
                "stages": [{"stage": rec["stage"], "ap": _ap_row(rec["results"], car)}
                           for rec in done.records]}

    def _oracle_config(self, cfg: Any, source_ckpt: str) -> Any:
        """Pseudo target: one LD stage on the thinned scans with their labels, from scratch and
        without mimic (the paper's density alignment); the source model stands in as the D0 the
        runner needs (it neither teaches nor initialises here, only stage 0's row uses it)."""
        cfg = copy.deepcopy(cfg)
        ld = cfg.LIDAR_DISTILL
        ld.TARGET_MODE, ld.STAGES = None, [self.setting.mode]
        ld.USE_MIMIC, ld.INIT_STUDENT_FROM_TEACHER = False, False
        ld.pop("DISTILL", None)  # not read without the mimic: tuning it keeps the oracle
        ld.TEACHER_CKPT = source_ckpt
        ld.STAGE_EPOCHS = [self.run.preset.epochs["SOURCE"], self.run.preset.epochs["ORACLE"]]
        return cfg


def _replace_strings(node: Any, table: Mapping[str, str]) -> Any:
    """``node`` with every string found in ``table`` replaced (paths -> their role)."""
    if isinstance(node, dict):
        return {key: _replace_strings(value, table) for key, value in node.items()}
    if isinstance(node, list):
        return [_replace_strings(value, table) for value in node]
    return table.get(node, node) if isinstance(node, str) else node


def _start_definition(out_dir: Path, definition: Mapping[str, Any]) -> None:
    """The step folder's definition, written before anything else in it; a folder that holds
    another one (a digest prefix collision, or a hand edit) is refused, not mixed."""
    path = out_dir / DEFINITION
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: unreadable ({exc}); delete {out_dir}") from exc
        if stored != plain(definition):
            raise InputError(f"{path}: {out_dir} was started for another definition "
                             f"({describe(differences(stored, definition))}); delete it")
        return
    atomic_write_text(path, json.dumps(definition, indent=2, sort_keys=True) + "\n")


def _link(link: Path, target: Path) -> None:
    """``link`` -> ``target`` (relative), replaced atomically: where the table's step lives."""
    link.parent.mkdir(parents=True, exist_ok=True)
    relative = os.path.relpath(target, link.parent)
    if link.is_symlink() and os.readlink(link) == relative:
        return
    tmp = link.with_name(f".{link.name}.tmp-link")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(relative, tmp)
    os.replace(tmp, link)


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (data-loader workers): on a
    shared machine, CPU time / wall time says how much of the cores a step really had."""
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                          resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


def _mean_std(values: Sequence[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _frames_line(setting: Setting, preset: RunPreset, counts: Mapping[str, int]) -> str:
    sizes = preset_frames(setting.sim_preset, preset.sim_size)
    what = {"SOURCE_TRAIN": "source train", "TARGET_TRAIN": "target train (unlabelled)",
            "VAL": "target val"}
    parts = [f"{what[key]} {counts[key]} of {sizes[split]}"
             for key, split in zip(FRAME_KEYS, ("train", "train", "val"))]
    return (f"frames: {', '.join(parts)} (the first frames of the {preset.sim_size} "
            f"{setting.sim_preset} preset)")


def setting_summary(name: str, preset: RunPreset, runs: Sequence[SettingRun]) -> Dict[str, Any]:
    """One setting's rows over its seeds: per-seed AP and step wall times."""
    setting = SETTINGS[name]
    rows = []
    for method in preset.methods:
        results = [r.results[method] for r in runs]
        rows.append({"method": method, "label": STEPS[method][2],
                     **{label: [res["ap"][label] for res in results] for label, _ in METRICS},
                     "wall_s": [res["wall_s"] for res in results],
                     "cpu_s": [res["cpu_s"] for res in results]})
    source_s = [r.results["source"]["wall_s"] for r in runs]
    total_s = [sum(res["wall_s"] for res in r.results.values()) for r in runs]
    return {"setting": name, "title": setting.title, "seeds": [r.seed for r in runs],
            "frames": _frames_line(setting, preset, runs[0].data.counts),
            "epochs": dict(preset.epochs), "rows": rows, "source_wall_s": source_s,
            "total_wall_s": total_s}


def _caption(summary: Mapping[str, Any]) -> List[str]:
    seeds = summary["seeds"]
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else \
        f"mean ± std over seeds {seeds}"
    epochs = summary["epochs"]
    return [f"{summary['title']} ({summary['setting']}): Car AP R40, moderate, IoU 0.7; "
            f"{seed_text}",
            summary["frames"],
            f"epochs: source {epochs['SOURCE']}, each LD stage {epochs['LD_STAGE']}, "
            f"self-training {epochs['SELF_TRAIN']}, oracle {epochs['ORACLE']}"]


def _cells(summary: Mapping[str, Any]) -> List[List[str]]:
    rows = [["method", "AP_BEV", "AP_3D", "wall time", "CPU time"]]
    for row in summary["rows"]:
        rows.append([row["label"], _mean_std(row["AP_BEV"]), _mean_std(row["AP_3D"]),
                     _clock(statistics.mean(row["wall_s"])),
                     _clock(statistics.mean(row["cpu_s"]))])
    return rows


def format_table(summary: Mapping[str, Any]) -> str:
    """The setting's plain-text table with its caption and the shared source model's time."""
    rows = _cells(summary)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = _caption(summary)
    for k, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                               for i, (cell, w) in enumerate(zip(row, widths))))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append(f"source model (shared by every row): "
                 f"{_clock(statistics.mean(summary['source_wall_s']))}; all steps: "
                 f"{_clock(statistics.mean(summary['total_wall_s']))} per seed")
    return "\n".join(lines) + "\n"


def format_markdown(summary: Mapping[str, Any], image: Optional[str]) -> str:
    caption = _caption(summary)
    rows = _cells(summary)
    lines = [f"### {caption[0]}", "", "; ".join(caption[1:]) + ".", "",
             "| " + " | ".join(rows[0]) + " |", "|---" + "|---:" * (len(rows[0]) - 1) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows[1:]]
    lines += ["", f"Source model (shared by every row): "
                  f"{_clock(statistics.mean(summary['source_wall_s']))} per seed."]
    if image is not None:
        lines += ["", f"![{summary['setting']}]({image})"]
    return "\n".join(lines) + "\n"


def plot_setting(summary: Mapping[str, Any], path: Path) -> None:
    """Bars of AP_BEV and AP_3D per method, error bars = std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = summary["rows"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.4 * len(rows) + 2, 3.2))
    for k, (label, _) in enumerate(METRICS):
        values = np.array([row[label] for row in rows], dtype=float)
        err = values.std(axis=1, ddof=1) if values.shape[1] > 1 else None
        ax.bar(x + (k - 0.5) * 0.38, values.mean(axis=1), 0.38, yerr=err, capsize=3,
               label=label)
    ax.set_xticks(x, [row["label"] for row in rows], fontsize=8)
    ax.set_ylabel("AP R40 moderate (%)")
    ax.set_title(summary["title"], fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


# the paper's findings (Wei et al., ECCV 2022) as (left row, right row, scope, the finding). Scopes: every setting, the single-dataset (pseudo
# low-beam) ones, the cross-sensor one. The figures: PointPillars in the official repository's
# README; the paper has no LD + ST3D row for single-dataset targets.
CLAIMS = (("source_val", "direct", "all", "direct transfer loses much of the source model's AP "
           "(KITTI direct transfer: 65.91 AP_3D on 32 beams, 38.75 on 16*)"),
          ("ld", "direct", "all", "LD is far above direct transfer (KITTI 16*: 55.24 vs 38.75 "
                                  "AP_3D; Waymo -> nuScenes: 19.12 vs 12.1)"),
          ("direct", "st3d", "single", "ST3D alone is below direct transfer on single-dataset "
                                       "targets (KITTI 16*: 37.02 vs 38.75 AP_3D)"),
          ("st3d", "direct", "cross", "ST3D alone is above direct transfer across datasets "
                                      "(Waymo -> nuScenes: 15.6 vs 12.1 AP_3D)"),
          ("ld_st3d", "ld", "cross", "LD + ST3D is above LD across datasets (Waymo -> "
                                     "nuScenes: 20.97 vs 19.12 AP_3D)"))


def check_claims(summaries: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Each claim of the paper against each setting that has both rows: the mean AP_BEV and
    AP_3D gaps (left - right) and whether their signs agree with it ("yes": both positive,
    "no": both negative, "mixed"). Both metrics are shown because at CPU-sized schedules AP_3D
    at IoU 0.7 is a few points at most, where one more box matched flips a sign."""
    out = []
    for left, right, scope, text in CLAIMS:
        for summary in summaries:
            kind = "single" if SETTINGS[summary["setting"]].mode is not None else "cross"
            rows = {row["method"]: row for row in summary["rows"]}
            if left not in rows or right not in rows or scope not in ("all", kind):
                continue
            gaps = {label: statistics.mean(rows[left][label]) - statistics.mean(rows[right][label])
                    for label, _ in METRICS}
            signs = {gap > 0 for gap in gaps.values()}
            agrees = "mixed" if len(signs) > 1 else ("yes" if signs == {True} else "no")
            out.append({"claim": text, "setting": summary["setting"], "gaps": gaps,
                        "agrees": agrees})
    return out


def format_claims(summaries: Sequence[Mapping[str, Any]]) -> str:
    labels = [label for label, _ in METRICS]
    lines = ["## Against the paper", "",
             "| paper's finding | setting | " + " | ".join(f"{label} gap (ours)" for label in labels)
             + " | agrees |", "|---|---|" + "---:|" * len(labels) + "---|"]
    for claim in check_claims(summaries):
        gaps = " | ".join(f"{claim['gaps'][label]:+.2f}" for label in labels)
        lines.append(f"| {claim['claim']} | {claim['setting']} | {gaps} | {claim['agrees']} |")
    return "\n".join(lines) + "\n"


def write_report(report: Mapping[str, Any], docs_dir: Path, command: str) -> Path:
    """docs_dir/<preset>.md (one table per setting) and docs_dir/img/<preset>_<setting>.png."""
    parts = [f"# Benchmark: {report['description']}", "",
             "Written by `" + command + "`; every number below is a step's result.json in "
             "its output folder (a step finished earlier, by a piece of the run such as "
             "`--setting` / `--methods` or before a kill, is reused, not recomputed).", ""]
    for summary in report["settings"]:
        image = f"img/{report['preset']}_{summary['setting']}.png"
        plot_setting(summary, docs_dir / image)
        parts.append(format_markdown(summary, image))
    parts.append(format_claims(report["settings"]))
    path = docs_dir / f"{report['preset']}.md"
    atomic_write_text(path, "\n".join(parts))
    return path


def run_preset(preset: RunPreset, output: Path, data_dir: Optional[PathLike] = None,
               workers: int = 2, progress: bool = True,
               announce: Callable[[str], None] = print) -> Dict[str, Any]:
    """Every setting, seed and method of ``preset``; prints and returns the tables
    (also written to OUTPUT/<preset>/summary.{json,txt})."""
    device = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    run = RunContext(preset, Path(output), DistContext(0, 1, device), workers, progress,
                     announce)
    summaries = []
    for name in preset.settings:
        setting = SETTINGS[name]
        announce(f"== {name}: simulated data ({setting.sim_preset}, {preset.sim_size}), "
                 "made once and reused")
        data = prepare_data(setting, preset, data_dir, max(workers, 1), progress)
        runs = []
        for seed in preset.seeds:
            setting_run = SettingRun(run, name, seed, data)
            for method in preset.methods:
                setting_run.get(method)
            runs.append(setting_run)
        summaries.append(setting_summary(name, preset, runs))
    report = {"preset": preset.name, "description": preset.description, "settings": summaries}
    text = "\n".join(format_table(s) for s in summaries)
    root = run.output / preset.name
    atomic_write_text(root / "summary.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(root / "summary.txt", text)
    announce("\n" + text)
    return report
