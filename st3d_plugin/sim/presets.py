"""Named simulated datasets (configs/sim/NAME.yaml) generated once into a cache and reused.

The cache is ``$ST3D_LD_DATA_DIR`` or ``data/sim`` under the current directory; preset NAME at
SIZE lives in CACHE/NAME/SIZE/DOMAIN/ (KITTI layout). A manifest.json, written only after every
domain is complete, marks the preset usable; an interrupted run resumes frame by frame.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Union

from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.config import read_yaml_mapping
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.resources import config_dir
from st3d_plugin.sim.dataset import check_crop, generate
from st3d_plugin.sim.lidar import sensor_from_profile
from st3d_plugin.sim.scene import SceneConfig

PathLike = Union[str, os.PathLike]
PRESET_DIR = config_dir("sim")
SIZES = ("tiny", "small", "default", "benchmark")
SPLITS = ("train", "val")
MANIFEST = "manifest.json"
STARTED = "definition.json"  # written first: the definition the frames under it come from
PRESET_KEYS = ("DESCRIPTION", "CROP", "SCENE", "DOMAINS", "SIZES")
DOMAIN_KEYS = ("SENSOR", "SEED", "SCENE")


@dataclass(frozen=True)
class Domain:
    sensor: str
    seed: int
    scene: SceneConfig


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def cache_dir(data_dir: Optional[PathLike] = None) -> Path:
    """Where presets are generated: the argument, else $ST3D_LD_DATA_DIR, else ./data/sim."""
    if data_dir is not None:
        return Path(data_dir)
    return Path(os.environ.get("ST3D_LD_DATA_DIR") or Path.cwd() / "data" / "sim")


def _raw_preset(name: str) -> tuple[Path, Dict[str, Any]]:
    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        raise InputError(f"unknown preset {name!r}; known: {available_presets()}")
    raw = read_yaml_mapping(path, "a preset")
    unknown = sorted(set(raw) - set(PRESET_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown preset keys {unknown}; allowed: {list(PRESET_KEYS)}")
    return path, raw


def preset_domains(name: str) -> Dict[str, Domain]:
    """The preset's domains with their sensor, seed and (merged) scene distribution."""
    path, raw = _raw_preset(name)
    base = raw.get("SCENE") or {}
    domains = raw.get("DOMAINS")
    if not isinstance(domains, dict) or not domains:
        raise InputError(f"{path}: DOMAINS should be a non-empty mapping")
    out = {}
    for key, spec in domains.items():
        if not isinstance(spec, dict) or set(spec) - set(DOMAIN_KEYS) or "SENSOR" not in spec:
            raise InputError(f"{path}: DOMAINS.{key} should be a mapping with SENSOR and "
                             f"optional {list(DOMAIN_KEYS[1:])}")
        seed = spec.get("SEED", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"{path}: DOMAINS.{key}.SEED={seed!r} should be an integer >= 0")
        sensor_from_profile(load_profile(spec["SENSOR"]))
        scene = SceneConfig.from_dict({**base, **(spec.get("SCENE") or {})}, str(path))
        out[str(key)] = Domain(str(spec["SENSOR"]), seed, scene)
    return out


def preset_frames(name: str, size: str) -> Dict[str, int]:
    path, raw = _raw_preset(name)
    if size not in SIZES:
        raise InputError(f"size={size!r} should be one of {list(SIZES)}")
    sizes = raw.get("SIZES") or {}
    spec = sizes.get(size) if isinstance(sizes, dict) else None
    if (not isinstance(spec, dict) or set(spec) != set(SPLITS)
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                       for v in spec.values())):
        raise InputError(f"{path}: SIZES.{size} should map {list(SPLITS)} to frame counts >= 1")
    return dict(spec)


def preset_crop(name: str) -> str:
    path, raw = _raw_preset(name)
    try:
        return check_crop(raw.get("CROP", "camera"))
    except InputError as exc:
        raise InputError(f"{path}: CROP: {exc}") from exc


def preset_root(name: str, size: str = "default", data_dir: Optional[PathLike] = None) -> Path:
    return cache_dir(data_dir) / name / size


def ensure_preset(name: str, size: str = "default", data_dir: Optional[PathLike] = None,
                  workers: int = 1, progress: bool = True) -> Dict[str, Path]:
    """KITTI roots per domain of preset ``name``: reused when its manifest matches the preset
    definition, otherwise generated (resuming any finished frames)."""
    domains = preset_domains(name)
    frames = preset_frames(name, size)
    crop = preset_crop(name)
    root = preset_root(name, size, data_dir)
    roots = {key: root / key for key in domains}
    _, raw = _raw_preset(name)
    # the frames depend on the sizes through ``frames`` only: adding a size keeps every cache
    definition = {key: value for key, value in raw.items() if key != "SIZES"}
    manifest = {"preset": name, "size": size, "definition": definition, "frames": frames}
    manifest_path = root / MANIFEST
    if manifest_path.is_file():
        try:
            if json.loads(manifest_path.read_text()) == manifest:
                return roots
        except json.JSONDecodeError as exc:
            raise InputError(f"{manifest_path}: damaged manifest ({exc}); delete it to resume "
                             "generation") from exc
    started = root / STARTED
    if started.is_file() and json.loads(started.read_text()) != manifest:
        raise InputError(f"{root}: holds frames of an older definition of preset {name!r}; "
                         "delete that folder to regenerate it")
    atomic_write_text(started, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    splits = {"train": list(range(frames["train"])),
              "val": list(range(frames["train"], frames["train"] + frames["val"]))}
    for key, domain in domains.items():
        generate(roots[key], domain.sensor, splits, domain.seed, domain.scene, workers=workers,
                 crop=crop, progress=progress, desc=f"{name}/{size}/{key}")
    atomic_write_text(manifest_path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return roots
