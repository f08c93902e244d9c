"""``BEAM_LABELS``: where a frame's beam labels come from, one grammar for every key that sets it.

The keys: ``LIDAR_DISTILL.BEAM_LABELS`` (the middle domain of ``st3d-ld train``),
``DATA_CONFIG_TAR.PSEUDO_BEAMS.BEAM_LABELS`` (a pseudo low-beam target) and the pcdet adapter's
``LIDAR_DISTILL.BEAM_LABELS`` (configs/pcdet/). The forms:

- ``ring``: the data's ring channel (the ring sidecar of a KITTI-layout root, which pasted
  database objects carry along), strict: a frame without one is an error;
- ``ring_or_default``, the default: the ring channel where a frame has one, else the default
  labeller (what ``ring`` meant in the first two keys before they shared this grammar);
- ``ring:K`` / ``row:K``: column K of the points holds the laser index (0 = lowest) / the
  range-image row (0 = top beam, Waymo);
- a labelling method of ``labelling.METHODS`` (``default``, ``offset_lines``, ``kmeans``,
  ``uniform``): labels computed from the scan's geometry.

Read labels (ring channel, column) are checked to be integers in [0, num_beams) but may leave
beams empty (a camera-cropped scan misses whole lasers); computed ones may not.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from st3d_plugin.beams.labelling import METHOD_ALIASES, METHODS, label_beams, ring_beams
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.errors import InputError

RING = "ring"
RING_OR_DEFAULT = "ring_or_default"
DEFAULT_BEAM_LABELS = RING_OR_DEFAULT
COLUMN_KINDS = ("ring", "row")  # ring: 0 = lowest laser (nuScenes); row: 0 = top (Waymo)
LABELLING_METHODS = tuple(sorted((set(METHODS) | set(METHOD_ALIASES)) - {RING}))
BEAM_LABELS_FORMS = (
    "'ring' (the data's ring channel, strict), 'ring_or_default' (the ring channel where a frame "
    "has one, else the default labeller), 'ring:K' / 'row:K' (column K of the points: laser "
    "index, 0 = lowest / range-image row, 0 = top) or a labelling method "
    f"({', '.join(map(repr, LABELLING_METHODS))})")


@dataclass(frozen=True)
class BeamLabelSource:
    """A parsed ``BEAM_LABELS`` value: read labels (the ring channel, a column) and/or a
    labelling method (alone, or for the frames without a ring channel)."""

    text: str  # as written
    ring_channel: bool = False  # the data's ring channel, where a frame has one
    column: Optional[int] = None  # a column of the points
    from_top: bool = False  # the column counts range-image rows from the top beam
    method: Optional[str] = None  # the labelling method, as written (``default``, ``kmeans``...)
    where: str = field(default="BEAM_LABELS", compare=False)  # the key, for messages

    @classmethod
    def parse(cls, text: Any, where: str = "BEAM_LABELS") -> "BeamLabelSource":
        """``text`` in the grammar of this module; ``where`` names the key in the InputError."""
        source = _read(text, where)
        if source is None:
            raise InputError(f"{where}={text!r} should be {BEAM_LABELS_FORMS}")
        return source

    @property
    def strict_ring(self) -> bool:
        """Only the data's ring channel will do (``ring``)."""
        return self.ring_channel and self.method is None

    def labeller(self, num_beams: int, *, reference: Optional[Callable[[], np.ndarray]] = None,
                 reference_name: str = "", seed: int = 0) -> Optional[SensorLabeller]:
        """The method's labeller for the frames of one sensor (the default one fitted once, on
        ``reference``); None where labels are only read."""
        if self.method is None:
            return None
        return SensorLabeller(num_beams, self.method, reference=reference,
                              reference_name=reference_name, seed=seed)

    def labels(self, points: np.ndarray, num_beams: int, ring: Optional[np.ndarray] = None, *,
               seed: int = 0, source: str = "points",
               labeller: Optional[SensorLabeller] = None) -> np.ndarray:
        """Beam label per point (int64, input order, 0 = lowest beam). ``ring``: the frame's
        ring channel, if the data has one; ``labeller``: ``self.labeller(...)`` for a stream of
        one sensor's frames (else the method labels this scan alone, seeded by ``seed``)."""
        if self.column is not None:
            if self.column >= points.shape[1]:
                raise InputError(f"{source}: {self.where}={self.text!r} but the points have "
                                 f"{points.shape[1]} columns")
            labels = ring_beams(points[:, self.column], num_beams, len(points), source)
            return num_beams - 1 - labels if self.from_top else labels
        if self.ring_channel and ring is not None:
            return ring_beams(ring, num_beams, len(points), source)
        if self.method is None:
            raise InputError(f"{source}: {self.where}={self.text!r} reads the data's ring "
                             f"channel, which this frame has none of: {RING_OR_DEFAULT!r} labels "
                             "such frames with the default labeller (what 'ring' did there "
                             "before), 'ring:K' reads a ring in column K of the points")
        if labeller is None:
            return label_beams(points, num_beams, self.method, ring=ring, seed=seed,
                               source=source)
        return labeller.labels(points, ring=ring, seed=seed, source=source)


def _read(text: Any, where: str) -> Optional[BeamLabelSource]:
    """The source ``text`` spells, or None when it is not one."""
    if not isinstance(text, str):
        return None
    if text == RING:
        return BeamLabelSource(text, ring_channel=True, where=where)
    if text == RING_OR_DEFAULT:
        return BeamLabelSource(text, ring_channel=True, method="default", where=where)
    if text in LABELLING_METHODS:
        return BeamLabelSource(text, method=text, where=where)
    kind, sep, index = text.partition(":")
    if sep and kind in COLUMN_KINDS and index.isdecimal():
        return BeamLabelSource(text, column=int(index), from_top=kind == "row", where=where)
    return None


def is_beam_labels(value: Any) -> bool:
    """``value`` is a ``BEAM_LABELS`` value (the check of a config key table)."""
    return _read(value, "") is not None


# (default, check, what the check wants): the BEAM_LABELS entry of a config key table
BEAM_LABELS_KEY = (DEFAULT_BEAM_LABELS, is_beam_labels, BEAM_LABELS_FORMS)
