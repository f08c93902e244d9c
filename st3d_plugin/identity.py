"""What a result was made from: a canonical digest of a resolved config (or any JSON-able
record) and the dotted keys in which two of them differ.

A rerun compares digests to decide between reusing a result, computing a new one and refusing to
resume; the differences name the reason in the log or the error, so that a user sees
``LIDAR_DISTILL.DISTILL.NUM_ROIS: 128 -> 64`` instead of "another definition".
"""
from __future__ import annotations

import hashlib
import json
from typing import Any, List, Mapping


def plain(value: Any) -> Any:
    """``value`` as plain JSON types (EasyDict -> dict, tuple -> list, Path -> str)."""
    return json.loads(json.dumps(value, default=str))


def digest(value: Any) -> str:
    """SHA-256 of ``value``'s canonical JSON (keys sorted): equal records, equal digests."""
    text = json.dumps(plain(value), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def differences(old: Any, new: Any, prefix: str = "") -> List[str]:
    """Where ``new`` differs from ``old``, one ``KEY: old -> new`` line per dotted key
    (mappings are walked, any other value, lists included, is compared whole)."""
    old, new = plain(old), plain(new)
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: List[str] = []
        for key in sorted(set(old) | set(new), key=str):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in old:
                out.append(f"{name}: added ({_short(new[key])})")
            elif key not in new:
                out.append(f"{name}: removed (was {_short(old[key])})")
            else:
                out.extend(differences(old[key], new[key], name))
        return out
    if old == new:
        return []
    return [f"{prefix or '(value)'}: {_short(old)} -> {_short(new)}"]


def describe(changes: List[str], limit: int = 6) -> str:
    """The first ``limit`` differences on one line, and how many more there are."""
    if not changes:
        return "no differences"
    text = "; ".join(changes[:limit])
    return text if len(changes) <= limit else f"{text}; and {len(changes) - limit} more"


def _short(value: Any, width: int = 60) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= width else text[:width - 3] + "..."
