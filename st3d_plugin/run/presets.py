"""Run presets (configs/run/NAME.yaml): which settings (source -> target pairs), methods, seeds,
frame subsets, epochs and config overrides; checked when read, with the file and key named."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import yaml

from st3d_plugin.checks import is_int
from st3d_plugin.config import override_pairs, read_yaml_mapping
from st3d_plugin.errors import InputError
from st3d_plugin.resources import config_dir
from st3d_plugin.run.registry import available_methods, available_steps

RUN_PRESET_DIR = config_dir("run")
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
FRAME_KEYS = ("SOURCE_TRAIN", "TARGET_TRAIN", "VAL")
EPOCH_KEYS = ("SOURCE", "LD_STAGE", "SELF_TRAIN", "ORACLE")
COST_KEYS = ("TRAIN", "DISTILL", "INFER")
PRESET_KEYS = ("DESCRIPTION", "SIM_SIZE", "SETTINGS", "METHODS", "SEEDS", "FRAMES", "EPOCHS",
               "BATCH_SIZE", "SET", "STEP_SET", "COST")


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
    if not isinstance(seeds, list) or not seeds or not all(is_int(s, 0) for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise InputError(f"{path}: SEEDS={seeds!r} should be a non-empty list of distinct "
                         "integers >= 0")
    if not is_int(raw.get("BATCH_SIZE"), 1):
        raise InputError(f"{path}: BATCH_SIZE={raw.get('BATCH_SIZE')!r} should be an int >= 1")
    overrides = raw.get("SET") or {}
    if not isinstance(overrides, Mapping):
        raise InputError(f"{path}: SET should map dotted config keys to values")
    step_overrides = raw.get("STEP_SET") or {}
    if not isinstance(step_overrides, Mapping) or set(step_overrides) - set(available_steps()) \
            or not all(isinstance(v, Mapping) for v in step_overrides.values()):
        raise InputError(f"{path}: STEP_SET should map step names out of {available_steps()} to "
                         "mappings of dotted config keys to values")
    return RunPreset(
        name=name, description=str(raw.get("DESCRIPTION", name)),
        sim_size=str(raw.get("SIM_SIZE", "default")),
        settings=_names(raw, "SETTINGS", tuple(SETTINGS), path),
        methods=_names(raw, "METHODS", available_methods(), path), seeds=tuple(seeds),
        frames=_mapping(raw, "FRAMES", FRAME_KEYS, lambda v: v is None or is_int(v, 1),
                        "an int >= 1 or null (every frame)", path),
        epochs=_mapping(raw, "EPOCHS", EPOCH_KEYS, lambda v: is_int(v, 1), "an int >= 1",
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
        unknown = [m for m in methods if m not in available_methods()]
        if unknown:
            raise InputError(f"--methods {unknown}: unknown; known: {available_methods()}")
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
