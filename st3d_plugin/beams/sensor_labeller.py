"""Beam labels for the many frames of one sensor: the default labeller is fitted once.

A sensor's laser geometry is fixed, so refitting the default (offset-lines) labeller on every
frame repeats the same work: a fit plus labelling costs several times a prediction. A
``SensorLabeller`` fits it once, on a reference frame the caller fixes (the first frame of a
sorted split or folder, so every worker and every run gets the same model), and then only
predicts. Each frame is checked first: where the model's coverage of the frame (the fraction of
points within a quarter beam gap of their line) falls below ``min_coverage``, the frame is
another sensor or a remounted one (2 cm of height or 0.2 degrees of pitch drop a KITTI model's
coverage from 0.98-1.0 to about 0.5), and it gets a fit of its own, seeded by the frame. A mixed
folder is thus labelled as well as by per-frame fits, only slower. Methods other than the
default (kmeans, uniform, ring) label each frame on its own, as ``label_beams`` does.
"""
from __future__ import annotations

from typing import Callable, Optional, Tuple

import numpy as np

from st3d_plugin.beams.label_checks import empty_beams
from st3d_plugin.beams.labelling import METHOD_ALIASES, OffsetLineBeams, fit_beam_model, label_beams
from st3d_plugin.beams.pointio import validate_points

MIN_COVERAGE = 0.9


class SensorLabeller:
    """``labels(points, ...)`` for every frame of one sensor; ``reference`` loads the frame the
    default labeller is fitted on (called once, lazily: a data-loader worker fits its own copy,
    the same one)."""

    def __init__(self, num_beams: int, method: str = "default", *,
                 reference: Optional[Callable[[], np.ndarray]] = None, reference_name: str = "",
                 seed: int = 0, min_coverage: float = MIN_COVERAGE,
                 tilt: Optional[Tuple[float, float]] = None) -> None:
        self.num_beams = num_beams
        self.tilt = tilt  # the mount's (roll_deg, pitch_deg) from calibration, or None (level)
        self.method = method
        self.reference = reference
        self.reference_name = reference_name or "the reference frame"
        self.seed = seed
        self.min_coverage = min_coverage
        self.refits = 0  # frames the fitted model did not cover, labelled by a fit of their own
        self._model: Optional[OffsetLineBeams] = None

    @property
    def fits_once(self) -> bool:
        return (self.reference is not None
                and METHOD_ALIASES.get(self.method, self.method) == "offset_lines")

    def fit(self) -> "SensorLabeller":
        """Fit the default labeller on the reference frame now (else on first use): before
        starting worker processes, so that they share one fit."""
        if self.fits_once and self._model is None:
            self._model = fit_beam_model([self.reference()], self.num_beams, seed=self.seed,
                                         source=self.reference_name, tilt=self.tilt)
        return self

    @property
    def model(self) -> OffsetLineBeams:
        """The default labeller fitted on the reference frame."""
        if not self.fits_once:
            raise ValueError(f"SensorLabeller({self.method!r}) without a reference fits no model")
        return self.fit()._model

    def labels(self, points: np.ndarray, *, ring: Optional[np.ndarray] = None, seed: int = 0,
               source: str = "points") -> np.ndarray:
        """Beam label per point (int64, input order, 0 = lowest beam); ``seed`` seeds a fit of
        this frame's own, should it need one."""
        if self.fits_once:
            validate_points(points, source)
            labels = self.model.predict(points)
            if (self.model.coverage(points, labels) >= self.min_coverage
                    and not empty_beams(labels, self.num_beams).size):
                return labels
            self.refits += 1  # not this sensor's geometry (or a beam went empty): fit the frame
        tilt = self.tilt if METHOD_ALIASES.get(self.method, self.method) == "offset_lines" else None
        return label_beams(points, self.num_beams, self.method, ring=ring, seed=seed,
                           source=source, tilt=tilt)

    def describe(self) -> dict:
        """What a manifest records of the labelling: a change of reference changes labels."""
        if not self.fits_once:
            return {"method": self.method, "fit": "per frame"}
        out = {"method": self.method, "fit": "once", "reference": self.reference_name,
               "min_coverage": self.min_coverage}
        if self.tilt is not None:  # absent for a level sensor: old manifests stay equal
            out["tilt"] = list(self.tilt)
        return out
