"""The record of what trains the checkpoints of one output folder, written once.

``config.yaml`` (the resolved config: bases merged, ``--set`` applied) and a JSON record (the
SHA-256 of the config sections this training reads, and the options that are not in the config:
batch size, epochs, seed, the starting checkpoint, ...) are written by the first run of a folder.
Only the sections read count, so that ST3D's layout keeps working: the source model in
``output/<cfg>/<tag>/`` is not refused when only ``SELF_TRAIN`` changed for its ``self_train/``. A resume with the same record
continues; a resume with anything else is refused with the differing keys named, because its
checkpoints would otherwise continue under another config and the folder's record would no
longer say what trained them.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Mapping, Sequence

import yaml

from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.identity import describe, differences, digest, plain

CONFIG_NAME = "config.yaml"
RECORD_NAME = "run.json"


def _read_json(path: Path) -> Dict[str, Any]:
    try:
        stored = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: damaged run record ({exc}); delete the folder to start "
                         "again") from exc
    if not isinstance(stored, dict):
        raise InputError(f"{path}: damaged run record (not a mapping)")
    return stored


def _stored_config(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None


def _sections(config: Any, reads: Sequence[str]) -> Any:
    if not isinstance(config, Mapping):
        return None
    return {key: config[key] for key in reads if key in config}


def save_config(cfg: Mapping[str, Any], path: Path) -> None:
    """The resolved config (bases merged, --set applied) as YAML, for provenance."""
    atomic_write_text(path, yaml.safe_dump(plain(cfg), sort_keys=False))


def claim_run_dir(output_dir: Path, cfg: Mapping[str, Any], options: Mapping[str, Any],
                  reads: Sequence[str], record_name: str = RECORD_NAME) -> str:
    """Write ``config.yaml`` and ``record_name`` in ``output_dir`` unless they are there; refuse
    (InputError naming the keys) when they describe other ``reads`` sections of the config or
    other options. Returns the digest of those sections. A folder from before these records
    (``config.yaml`` only) is adopted when its sections are the same."""
    output_dir = Path(output_dir)
    full = plain(cfg)
    config = _sections(full, reads)
    record = {"config_sha256": digest(config), "options": plain(options)}
    record_path, config_path = output_dir / record_name, output_dir / CONFIG_NAME
    if record_path.is_file():
        stored = _read_json(record_path)
        if stored == record:
            return record["config_sha256"]
        old_config = _sections(_stored_config(config_path), reads) \
            if stored.get("config_sha256") != record["config_sha256"] else config
        changes = differences({"options": stored.get("options"), "config": old_config},
                              {"options": record["options"], "config": config})
        if old_config is None:
            changes.insert(0, f"config: sha256 {stored.get('config_sha256')} -> "
                              f"{record['config_sha256']} ({config_path} unreadable)")
        raise InputError(f"{output_dir}: its checkpoints were made with another configuration "
                         f"({describe(changes)}); rerun with the same one, or use another "
                         "--extra_tag / output folder")
    if config_path.is_file():
        old_config = _sections(_stored_config(config_path), reads)
        if old_config != config:
            raise InputError(f"{output_dir}: holds a run of another configuration "
                             f"({describe(differences({'config': old_config}, {'config': config}))})"
                             "; use another --extra_tag / output folder")
    else:
        save_config(full, config_path)
    atomic_write_text(record_path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return record["config_sha256"]
