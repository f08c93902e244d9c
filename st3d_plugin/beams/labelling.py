"""Beam labelling: which laser of the sensor produced each point (0 = the lowest beam).

The front of the beam labellers: methods are registered by name in METHODS and ``label_beams``
is the one entry point. The simple methods (K-Means, uniform zenith bins, the data's ring) live
here; the default one, the offset-lines fit, in ``offset_lines`` (its starting lines in
``line_init``, its nearest-line table in ``line_table``), re-exported here for callers.
"""
from __future__ import annotations

import os
from typing import Callable, Dict, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from st3d_plugin.beams.geometry import zenith, zenith_range
from st3d_plugin.beams.label_checks import check_no_empty_beams, check_num_beams, empty_beams
from st3d_plugin.beams.laser_table import LaserTable, laser_table
from st3d_plugin.beams.offset_lines import OffsetLineBeams
from st3d_plugin.beams.pointio import validate_points
from st3d_plugin.beams.profiles import SensorProfile, load_profile, profile_source
from st3d_plugin.errors import InputError

__all__ = ["METHODS", "METHOD_ALIASES", "KMeansBeams", "OffsetLineBeams", "ProfileLabels",
           "UniformBeams", "empty_beams", "fit_beam_model", "label_beams", "label_with_profile",
           "ring_beams"]

_SPLIT_RATIO = 0.1  # centres closer than this fraction of the mean spacing split one beam
_MIN_RECOVERED = 10  # returns on a missing laser's table line that give it back (profiles)


class KMeansBeams:
    """The paper's baseline: 1-D K-Means on zenith, clusters numbered by centre (lowest first).

    scikit-learn is imported inside ``fit`` so that importing the beam toolkit stays fast.
    """

    def __init__(self, num_beams: int, seed: int = 0, n_init: str | int = "auto") -> None:
        self.num_beams = num_beams
        self.seed = seed
        self.n_init = n_init

    def fit(self, points: np.ndarray, source: str = "points") -> "KMeansBeams":
        from sklearn.cluster import KMeans

        theta = zenith(points)
        check_num_beams(self.num_beams, theta.size, source)
        distinct = np.unique(theta).size
        if distinct < self.num_beams:
            raise InputError(f"{source}: only {distinct} distinct zenith values for "
                             f"num_beams={self.num_beams}")
        km = KMeans(n_clusters=self.num_beams, n_init=self.n_init, random_state=self.seed)
        km.fit(theta[:, None])
        centers = np.sort(km.cluster_centers_[:, 0])
        spacing = np.diff(centers)
        if spacing.size > 1 and spacing.min() < _SPLIT_RATIO * spacing.mean():
            raise InputError(
                f"{source}: K-Means put two of num_beams={self.num_beams} centres "
                f"{np.degrees(spacing.min()):.3f} deg apart (mean spacing "
                f"{np.degrees(spacing.mean()):.3f} deg): the scan shows fewer zenith "
                "clusters than beams")
        self.centers_ = centers
        return self

    def predict(self, points: np.ndarray) -> np.ndarray:
        """Nearest centre in zenith, as an index into the sorted centres."""
        theta = zenith(points)
        mids = 0.5 * (self.centers_[1:] + self.centers_[:-1])
        return np.searchsorted(mids, theta).astype(np.int64)


class UniformBeams:
    """Conventional range-image rows: ``num_beams`` equal zenith bins over the measured VFOV."""

    def __init__(self, num_beams: int) -> None:
        self.num_beams = num_beams

    def fit(self, points: np.ndarray, source: str = "points") -> "UniformBeams":
        check_num_beams(self.num_beams, points.shape[0], source)
        low, high = zenith_range(points)
        if not high > low:
            raise InputError(f"{source}: all points share one zenith; cannot split it into "
                             f"num_beams={self.num_beams} beams")
        self.edges_ = np.linspace(low, high, self.num_beams + 1)
        return self

    def predict(self, points: np.ndarray) -> np.ndarray:
        inner = self.edges_[1:-1]
        return np.searchsorted(inner, zenith(points), side="right").astype(np.int64)


def ring_beams(ring: Optional[np.ndarray], num_beams: int, n_points: int,
               source: str = "points") -> np.ndarray:
    """A dataset's own ring column, checked: one integer in [0, num_beams) per point."""
    if ring is None:
        raise InputError(f"{source}: method 'ring' needs the scan's ring column (ring=None)")
    ring = np.asarray(ring)
    if ring.shape != (n_points,):
        raise InputError(f"{source}: ring has shape {ring.shape}, expected ({n_points},)")
    if not np.isfinite(ring).all() or not np.array_equal(ring, np.round(ring)):
        raise InputError(f"{source}: ring values should be integers")
    labels = ring.astype(np.int64)
    low, high = int(labels.min()), int(labels.max())
    if low < 0 or high >= num_beams:
        raise InputError(f"{source}: ring values span [{low}, {high}], should lie in "
                         f"[0, num_beams={num_beams})")
    return labels


LabelFn = Callable[[np.ndarray, int, Optional[np.ndarray], int, str], np.ndarray]


def _kmeans(points, num_beams, ring, seed, source):
    return KMeansBeams(num_beams, seed=seed).fit(points, source).predict(points)


def _uniform(points, num_beams, ring, seed, source):
    return UniformBeams(num_beams).fit(points, source).predict(points)


def _offset_lines(points, num_beams, ring, seed, source):
    return OffsetLineBeams(num_beams, seed=seed).fit(points, source).predict(points)


def _ring(points, num_beams, ring, seed, source):
    return ring_beams(ring, num_beams, points.shape[0], source)


METHODS: Dict[str, LabelFn] = {
    "offset_lines": _offset_lines,
    "kmeans": _kmeans,
    "uniform": _uniform,
    "ring": _ring,
}
METHOD_ALIASES = {"default": "offset_lines"}


def fit_beam_model(frames: Sequence[np.ndarray], num_beams: int, *, seed: int = 0,
                   n_init: int = 3, source: str = "frames",
                   tilt: Optional[Tuple[float, float]] = None) -> OffsetLineBeams:
    """The default labeller fitted once on one or more frames of a sensor, pooled: pass it to
    ``label_beams(..., model=)`` to label later frames of that sensor without refitting.
    Pooling frames shows each laser at more ranges, which pins its line better; a one-off fit
    can afford ``n_init`` starts (3: on KITTI, 12 fits on frame 0 labelled frames 0-2 at
    >= 0.9993, against >= 0.98 with one start)."""
    if len(frames) == 0:
        raise InputError(f"{source}: no frames to fit a beam model on")
    for i, frame in enumerate(frames):
        validate_points(frame, f"{source}[{i}]")
    pooled = np.concatenate([np.asarray(f)[:, :3] for f in frames])
    return OffsetLineBeams(num_beams, seed=seed, n_init=n_init, tilt=tilt).fit(pooled, source)


def label_beams(points: np.ndarray, num_beams: int, method: str = "default", *,
                ring: np.ndarray | None = None, seed: int = 0, source: str = "points",
                model: OffsetLineBeams | None = None,
                tilt: Optional[Tuple[float, float]] = None) -> np.ndarray:
    """Beam label per point (int64, input order, 0 = lowest beam) by the named method; with a
    ``model`` from ``fit_beam_model`` the default method only predicts (no fit per frame).
    ``tilt`` (default method only): the mount's (roll_deg, pitch_deg) from calibration, for
    data stored in a frame whose z is not the spin axis (docs/beams_labelling.md, "Tilted
    mounts")."""
    name = METHOD_ALIASES.get(method, method)
    if name not in METHODS:
        raise InputError(f"unknown beam labelling method {method!r}; known: "
                         f"{sorted(set(METHODS) | set(METHOD_ALIASES))}")
    validate_points(points, source)
    check_num_beams(num_beams, points.shape[0], source)
    if tilt is not None and (name != "offset_lines" or model is not None):
        raise InputError(f"{source}: tilt= is an option of the default method's fit "
                         f"(method={method!r}{', model= given' if model is not None else ''})")
    if tilt is not None:
        fitted = OffsetLineBeams(num_beams, seed=seed, tilt=tilt).fit(points, source)
        labels = fitted.predict(points)
    elif model is None:
        labels = METHODS[name](points, num_beams, ring, seed, source)
    elif name != "offset_lines":
        raise InputError(f"{source}: model= is a fitted offset_lines labeller; method={method!r} "
                         "cannot use it")
    elif model.num_beams != num_beams:
        raise InputError(f"{source}: model has num_beams={model.num_beams}, labelling asked "
                         f"for num_beams={num_beams}")
    else:
        labels = model.predict(points)
    check_no_empty_beams(labels, num_beams, source, method)
    return labels


class ProfileLabels(NamedTuple):
    """Beam labels named by a profile's laser table, and the lasers the scan does not hold."""

    labels: np.ndarray  # int64 per point, input order: the profile's laser (0 = lowest)
    missing: np.ndarray  # the profile's lasers that no point was given, ascending


def label_with_profile(points: np.ndarray, profile: Union[str, os.PathLike, SensorProfile], *,
                       seed: int = 0, source: str = "points",
                       tilt: Optional[Tuple[float, float]] = None) -> ProfileLabels:
    """The default labeller for a scan that may miss lasers (upward lasers into the sky, a
    blocked sector): the lines the scan shows are fitted, then named by the profile's laser
    table (SIMULATION.ELEVATION_BLOCKS: each line's elevation where its points are, matched
    in order to the table's lines there), so beam k is the profile's laser k. A scan holding every laser is
    labelled exactly as ``label_beams(points, beams)``. Refused, saying why: a profile without
    a laser table, a scan with too few points, a line that matches no laser of the table."""
    where = profile_source(profile)
    table = laser_table(load_profile(profile), where)
    K = table.beams
    validate_points(points, source)
    check_num_beams(K, points.shape[0], source)
    model = OffsetLineBeams(K, seed=seed, tilt=tilt, fewer_ok=True).fit(points, source)
    fitted = model.predict(points)
    coords = model.line_coords(points)
    u, v = model.line_centres(points, fitted, coords=coords)  # each line against the table
    index = _match_table(u, v, table, source, where)  # the identity when no laser is missing
    labels = _recover_merged_lasers(index.take(fitted), *coords, table)
    return ProfileLabels(labels, empty_beams(labels, K))


def _recover_merged_lasers(labels: np.ndarray, u: np.ndarray, v: np.ndarray,
                           table: LaserTable) -> np.ndarray:
    """Give back a laser the fit merged into a neighbour's line. A laser with a few dozen
    returns has only a few in the fit's sample, too few for a line of its own, so its points
    go to the nearest fitted line, several beam gaps off them, and the laser reads as missing.
    The table says where its line is: the points that lie within a quarter laser spacing of a
    missing laser's table line (shifted as the data of its neighbours are shifted from
    theirs) and nearer to it than to their own laser's move to it, if at least
    _MIN_RECOVERED do; a laser that saw nothing gets none (its line holds no points)."""
    K = table.beams
    missing = empty_beams(labels, K)
    if not missing.size:
        return labels
    a, b = table.lines()
    res = v - a.take(labels) - b.take(labels) * u  # off the own laser's table line
    count = np.bincount(labels, minlength=K)
    present = np.flatnonzero(count)
    order = np.lexsort((res, labels))  # by laser, then residual: per-laser medians
    start = np.cumsum(count) - count
    shift = np.zeros(K)
    shift[present] = res.take(order.take(start[present] + count[present] // 2))
    shift[missing] = np.interp(missing, present, shift[present])
    spacing = np.diff(a)
    spacing = np.minimum(np.r_[np.inf, spacing], np.r_[spacing, np.inf])
    own = np.abs(res - shift.take(labels))
    loose = np.flatnonzero(own > 0.25 * spacing.take(labels))  # not on their own laser's line
    if not loose.size:
        return labels
    uu, vv = u.take(loose)[:, None], v.take(loose)[:, None]
    off = np.abs(vv - a[missing] - b[missing] * uu - shift[missing])  # (loose points, missing)
    near = np.argmin(off, axis=1)
    dist = off[np.arange(loose.size), near]
    take = (dist < 0.25 * spacing[missing].take(near)) & (dist < own.take(loose))
    found = np.bincount(near[take], minlength=missing.size) >= _MIN_RECOVERED
    take &= found.take(near)
    if not take.any():
        return labels
    labels = labels.copy()
    labels[loose[take]] = missing.take(near[take])
    return labels


def _match_table(u: np.ndarray, v: np.ndarray, table: LaserTable, source: str,
                 where: str) -> np.ndarray:
    """The table laser of each fitted line (lowest first), in order: the monotone matching
    with the least squared elevation difference where each line's points are (its mean
    (u, v): the table's line there, a + b u, against v), by dynamic programming over lines x
    lasers; done twice, the second time after removing the median difference (a table a
    little off the sensor's, as a nominal one is)."""
    a, b = table.lines()
    seen = np.isfinite(u)
    u, v = np.where(seen, u, 0.0), np.where(seen, v, np.nan)
    fit = np.degrees(np.arctan(v))
    tab = np.degrees(np.arctan(a[None, :] + b[None, :] * u[:, None]))  # (lines, lasers)
    fit = np.where(seen, fit, np.degrees(np.arctan(a.mean())))  # a line without points: any
    elevation_deg = table.elevation_deg
    n, K = fit.size, elevation_deg.size
    shift = 0.0
    for _ in range(2):
        cost = np.where(seen[:, None], (fit[:, None] - shift - tab) ** 2, 0.0)
        acc, back = cost[0].copy(), np.zeros((n, K), dtype=np.int64)
        cols = np.arange(K)
        for i in range(1, n):  # a loop over lines: line i takes a laser above line i-1's
            prefix = np.minimum.accumulate(acc)
            arg = np.maximum.accumulate(np.where(acc == prefix, cols, 0))
            acc = np.full(K, np.inf)
            acc[1:] = cost[i, 1:] + prefix[:-1]
            back[i, 1:] = arg[:-1]
        match = np.empty(n, dtype=np.int64)
        match[-1] = int(np.argmin(acc))
        for i in range(n - 1, 0, -1):
            match[i - 1] = back[i, match[i]]
        rows = np.arange(n)
        shift = float(np.median((fit - tab[rows, match])[seen]))
    spacing = np.diff(elevation_deg)
    local = np.minimum(np.r_[np.inf, spacing], np.r_[spacing, np.inf])[match]
    off = np.where(seen, np.abs(fit - shift - tab[rows, match]), 0.0)
    bad = np.flatnonzero(off > 0.75 * local)
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{source}: the scan's beam at {fit[i]:.2f} deg matches no laser of {where} "
            f"(nearest {tab[i, match[i]]:.2f} deg, lasers {local[i]:.2f} deg apart there): "
            "is it that sensor's profile, and is the scan level (--tilt)?")
    return match
