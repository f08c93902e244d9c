"""YAML configs in OpenPCDet's style: ``_BASE_CONFIG_`` inheritance, EasyDict, ``--set`` overrides.

Unlike OpenPCDet, overrides are checked: an unknown key or a value of the wrong type is an error,
so a typo on the command line cannot silently train the wrong model.
"""
from __future__ import annotations

import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence, Union

import yaml
from easydict import EasyDict

from st3d_plugin.errors import InputError
from st3d_plugin.resources import config_dir

CONFIG_ROOT = config_dir()
BASE_KEY = "_BASE_CONFIG_"


def _resolve_base(base: str, including_file: Path) -> Path:
    """A base path is tried relative to the including file, then to ``configs/``, then as given."""
    for candidate in (including_file.parent / base, CONFIG_ROOT / base, Path(base)):
        if candidate.is_file():
            return candidate
    raise InputError(f"{including_file}: {BASE_KEY} {base!r} not found")


def _merge(base: dict, override: Mapping) -> dict:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(dict(merged[key]), value)
        else:
            merged[key] = value
    return merged


def read_yaml_mapping(path: Path, what: str = "a config") -> dict:
    """One YAML file as a dict (an empty file is {}), read with ``yaml.safe_load``; an
    unreadable file, bad YAML or a non-mapping is an InputError naming the file and ``what``
    it should have been (a config, a preset, a sensor profile)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror})") from exc
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(raw, dict):
        raise InputError(f"{path}: {what} must be a mapping, got {type(raw).__name__}")
    return raw


def _load_raw(path: Path, chain: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in chain:
        raise InputError(f"{path}: {BASE_KEY} cycle through {' -> '.join(map(str, chain))}")
    return _resolve_nested(read_yaml_mapping(path), path, chain + (path,))


def _resolve_nested(node: dict, path: Path, chain: tuple[Path, ...]) -> dict:
    """Resolve ``_BASE_CONFIG_`` at any depth (OpenPCDet uses it under DATA_CONFIG)."""
    out: dict = {}
    if BASE_KEY in node:
        out = _load_raw(_resolve_base(str(node[BASE_KEY]), path), chain)
    body = {}
    for key, value in node.items():
        if key == BASE_KEY:
            continue
        body[key] = _resolve_nested(value, path, chain) if isinstance(value, dict) else value
    return _merge(out, body)


def load_config(path: os.PathLike | str) -> EasyDict:
    """Read a YAML config with its ``_BASE_CONFIG_`` chain into an EasyDict."""
    return EasyDict(_load_raw(Path(path)))


def _parse_value(text: str, current: Any, key: str) -> Any:
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"--set {key}: cannot parse {text!r} ({exc})") from exc
    if current is None or value is None:
        return value
    if isinstance(current, bool) or isinstance(value, bool):
        if not (isinstance(current, bool) and isinstance(value, bool)):
            raise InputError(f"--set {key}={text!r}: expected a bool like the current {current!r}")
        return value
    if isinstance(current, float) and isinstance(value, (int, float)):
        return float(value)
    if isinstance(current, int) and isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(current, (list, tuple)) and isinstance(value, (list, tuple)):
        return list(value)
    if isinstance(current, Mapping) and isinstance(value, Mapping):
        return EasyDict(value)  # a whole section: its keys are checked where it is read
    if type(current) is not type(value) and not isinstance(value, type(current)):
        raise InputError(
            f"--set {key}={text!r}: expected {type(current).__name__} like the current "
            f"{current!r}, got {type(value).__name__}")
    return value


def override_pairs(pairs: Sequence[str]) -> list[tuple[str, str]]:
    """``--set KEY VALUE [KEY VALUE ...]`` as (key, text) pairs; an odd count is an InputError."""
    if len(pairs) % 2:
        raise InputError(f"--set takes KEY VALUE pairs, got an odd count: {list(pairs)}")
    return list(zip(pairs[0::2], pairs[1::2]))


def apply_overrides(cfg: EasyDict, pairs: Sequence[str]) -> EasyDict:
    """Apply ``--set KEY VALUE [KEY VALUE ...]``; keys are dotted (``OPTIMIZATION.LR``)."""
    for key, text in override_pairs(pairs):
        node = cfg
        parts = key.split(".")
        for depth, part in enumerate(parts):
            if not isinstance(node, Mapping) or part not in node:
                known = sorted(node) if isinstance(node, Mapping) else []
                where = ".".join(parts[:depth]) or "the config"
                raise InputError(f"--set {key}: unknown key {part!r} in {where}; known: {known}")
            if depth < len(parts) - 1:
                node = node[part]
        node[parts[-1]] = _parse_value(text, node[parts[-1]], key)
    return cfg


# A declared key table: key -> (default, check, what the check wants), or a nested table for a
# sub-section. Declaring the keys once gives defaults, unknown-key errors and range checks.
KeyTable = Mapping[str, Any]
REQUIRED = object()  # a default meaning "the key must be given"


def resolve_keys(block: Any, table: KeyTable, where: str) -> EasyDict:
    """``block`` checked against ``table`` with defaults filled in (recursively for nested
    tables); ``where`` names the section in the InputError of an unknown, missing or bad key."""
    if block is None:
        block = {}
    if not isinstance(block, Mapping):
        raise InputError(f"{where} should be a mapping of keys, got {block!r}")
    unknown = sorted(set(block) - set(table))
    if unknown:
        raise InputError(f"{where}: unknown keys {unknown}; known: {sorted(table)}")
    out = EasyDict()
    for key, spec in table.items():
        if isinstance(spec, Mapping):
            out[key] = resolve_keys(block.get(key), spec, f"{where}.{key}")
            continue
        default, check, wanted = spec
        if key not in block and default is REQUIRED:
            raise InputError(f"{where}.{key} is missing; it should be {wanted}")
        value = block.get(key, default)
        if not check(value):
            raise InputError(f"{where}.{key}={value!r} should be {wanted}")
        out[key] = value
    return out


@contextmanager
def naming_the_config(cfg_file: Union[str, os.PathLike], cfg: Mapping[str, Any],
                      how: str = "with its bases and --set") -> Iterator[None]:
    """An InputError about a key of the config (``DATA_CONFIG.X=... should be ...``, raised deep
    in the data layer, which knows the key but not the file) also names the file it was read
    from, and ``how`` it was changed."""
    try:
        yield
    except InputError as exc:
        text = str(exc)
        section = re.split(r"[.=\[:\s]", text, maxsplit=1)[0]
        if section in cfg and not text.startswith(str(cfg_file)):
            raise InputError(f"{cfg_file} ({how}): {text}") from exc
        raise
