"""ST3D's curriculum data augmentation (PROG_AUG): the augmentation ranges widen by SCALE at each
epoch listed in UPDATE_AUG. The ranges at an epoch are a pure function of the epoch, so a resumed
run sees exactly the augmentation an uninterrupted one would."""
from __future__ import annotations

import copy
from typing import Mapping, Sequence

from st3d_plugin.errors import InputError

# Augmentation name -> (config key holding a [low, high] range, the range's neutral value).
SCALED_RANGES = {
    "random_object_scaling": ("SCALE_UNIFORM_NOISE", 1.0),
    "random_world_scaling": ("WORLD_SCALE_RANGE", 1.0),
    "random_object_rotation": ("ROT_UNIFORM_NOISE", 0.0),
    "random_world_rotation": ("WORLD_ROT_ANGLE", 0.0),
}


def updates_before(epoch: int, update_epochs: Sequence[int]) -> int:
    """How many curriculum steps have happened when ``epoch`` starts (steps at epoch e count)."""
    return sum(1 for e in update_epochs if int(e) <= epoch)


def scale_augmentations(aug_list: Sequence[Mapping], intensity: float) -> list[dict]:
    """Widen each scalable range symmetrically about its neutral value by ``intensity``."""
    if intensity <= 0:
        raise InputError(f"PROG_AUG.SCALE={intensity} should be > 0")
    scaled = []
    for entry in aug_list:
        entry = copy.deepcopy(dict(entry))
        if entry.get("NAME") in SCALED_RANGES:
            key, neutral = SCALED_RANGES[entry["NAME"]]
            value = entry[key]  # a single v >= 0 means [-v, v], as the augmentor reads it
            low, high = (-value, value) if isinstance(value, (int, float)) else value
            half = max(high - neutral, neutral - low)
            if abs((high - neutral) - (neutral - low)) > 1e-6 * max(1.0, half):
                raise InputError(f"{entry['NAME']}.{key}={[low, high]} should be symmetric "
                                 f"about {neutral} for curriculum scaling")
            entry[key] = [neutral - half * intensity, neutral + half * intensity]
        scaled.append(entry)
    return scaled


def augmentations_for_epoch(aug_list: Sequence[Mapping], prog_aug: Mapping, epoch: int
                            ) -> list[dict]:
    """The augmentation list in force during ``epoch`` under PROG_AUG (ENABLED, UPDATE_AUG, SCALE)."""
    if not prog_aug or not prog_aug.get("ENABLED", False):
        return [dict(entry) for entry in aug_list]
    steps = updates_before(epoch, prog_aug.get("UPDATE_AUG", []))
    return scale_augmentations(aug_list, float(prog_aug.get("SCALE", 1.0)) ** steps)
