"""Beam labelling: which laser of the sensor produced each point (0 = the lowest beam).

Methods are registered by name in METHODS; ``label_beams`` is the one entry point.
"""
from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np

from st3d_plugin.beams.geometry import horizontal_range, planar_norm, zenith, zenith_range
from st3d_plugin.beams.pointio import validate_points
from st3d_plugin.errors import InputError


def _check_num_beams(num_beams: int, n_points: int, source: str) -> None:
    if isinstance(num_beams, bool) or not isinstance(num_beams, (int, np.integer)) or num_beams < 1:
        raise InputError(f"{source}: num_beams={num_beams!r} should be a positive integer")
    if n_points < num_beams:
        raise InputError(f"{source}: {n_points} points are fewer than num_beams={num_beams}")


def empty_beams(labels: np.ndarray, num_beams: int) -> np.ndarray:
    """The beams (0 = lowest) that no point was given."""
    return np.flatnonzero(np.bincount(labels, minlength=num_beams) == 0)


def _check_no_empty_beams(labels: np.ndarray, num_beams: int, source: str, method: str) -> None:
    empty = empty_beams(labels, num_beams)
    if empty.size:
        raise InputError(f"{source}: method {method!r} left {empty.size} of num_beams={num_beams} "
                         f"beams empty (first: beam {int(empty[0])}); the scan cannot support "
                         "that many beams")


_SPLIT_RATIO = 0.1  # centres closer than this fraction of the mean spacing split one beam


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
        _check_num_beams(self.num_beams, theta.size, source)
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
        _check_num_beams(self.num_beams, points.shape[0], source)
        low, high = zenith_range(points)
        if not high > low:
            raise InputError(f"{source}: all points share one zenith; cannot split it into "
                             f"num_beams={self.num_beams} beams")
        self.edges_ = np.linspace(low, high, self.num_beams + 1)
        return self

    def predict(self, points: np.ndarray) -> np.ndarray:
        inner = self.edges_[1:-1]
        return np.searchsorted(inner, zenith(points), side="right").astype(np.int64)


class OffsetLineBeams:
    """Beams as lines in (1/d, z/d): the default method, for sensors whose lasers sit off-centre.

    With d the horizontal range from the spin axis, a laser at elevation t_k whose origin is
    h_k above the sensor centre sees its points at z/d = tan(t_k) + h_k / d: a straight line in
    (u, v) = (1/d, z/d). Zenith clustering (K-Means, uniform bins) ignores the h_k / d term,
    which on an HDL-64E moves a laser's apparent zenith by several beam spacings at short
    range. The fit, on a random subsample of the points beyond ``min_range``:

    1. spin axis: the horizontal shift of the origin that makes the zenith histogram sharpest
       (a frame origin off the spin axis makes low beams' zenith vary with azimuth);
    2. initial lines: a Hough vote over slopes in [-max_slope, max_slope]. Each zenith region
       is corrected about its own typical range (so a wrong slope blurs a beam seen at one
       range only, such as a ground ring, without moving it) with a vote-weighted moving
       average of the region's best slope (a slope step inside a beam would split it). Peaks
       within 0.2 beam gaps of a more prominent one are dropped; the K most prominent
       remaining peaks of the corrected zenith histogram start the lines;
    3. refinement: alternate nearest-line assignment and per-line least squares (trimmed,
       slopes lightly ridged towards their firm neighbours' median, spin axis re-estimated),
       then up to four split/drop moves chosen by cost (split the line whose two-way split
       saves most, drop the line whose points cost least on their neighbours), each kept
       only if the refitted lines cut the clipped residual by 5 %;
    4. restarts (``n_init``, default 1): fresh subsamples, the lowest clipped residual wins.

    Assignment is exact nearest-line per range band, vectorised with a (band, zenith-cell)
    lookup table, so lines may cross. Needs neither point order nor a ring column. The lasers'
    geometry is fixed per sensor: fit once (``fit_beam_model``, optionally on several frames)
    and ``predict`` later frames, which costs a few ms per frame.
    """

    def __init__(self, num_beams: int, seed: int = 0, n_init: int = 1, n_sample: int = 8192,
                 min_range: float = 3.0, max_slope: float = 0.6) -> None:
        self.num_beams = num_beams
        self.seed = seed
        self.n_init = n_init
        self.n_sample = n_sample
        self.min_range = min_range
        self.max_slope = max_slope

    def fit(self, points: np.ndarray, source: str = "points") -> "OffsetLineBeams":
        K = self.num_beams
        _check_num_beams(K, points.shape[0], source)
        if not self.min_range > 0:
            raise InputError(f"{source}: min_range={self.min_range!r} should be > 0")
        if not self.max_slope > 0:
            raise InputError(f"{source}: max_slope={self.max_slope!r} should be > 0")
        if isinstance(self.n_init, bool) or not isinstance(self.n_init, int) or self.n_init < 1:
            raise InputError(f"{source}: n_init={self.n_init!r} should be a positive integer")
        far = np.flatnonzero(horizontal_range(points) > self.min_range)
        if far.size < 4 * K:
            raise InputError(f"{source}: only {far.size} points lie beyond min_range="
                             f"{self.min_range} m, too few to fit num_beams={K} beams")
        rng = np.random.default_rng(self.seed)

        def draw() -> Tuple[np.ndarray, ...]:
            pick = far[rng.integers(0, far.size, self.n_sample)]
            return tuple(points[pick, i].astype(np.float64) for i in range(3))

        check = draw()  # the first start's sample, and the sample that ranks all starts
        n_axis = max(self.n_sample // 8, 16 * K)
        spin = _axis_offset(*(c[:n_axis] for c in check), K)  # refined per start by _refine
        best = None
        for start in range(self.n_init):  # like KMeans' n_init: keep the lowest-cost start
            fitted = _fit_lines(check if start == 0 else draw(), K, spin, self.min_range,
                                self.max_slope, source)
            if self.n_init == 1:
                best = (0.0, fitted)
                break
            res = _cost(check, *fitted[:3], fitted[4])[2]
            cost = np.minimum(np.abs(res), _CLIP * fitted[5]).sum()
            if best is None or cost < best[0]:
                best = (cost, fitted)
        spin, a, b, u_ref, self.grid_, self.gap_ = best[1]
        order = np.argsort(a + b * u_ref)  # lowest beam first, compared at a typical range
        self.axis_offset_, self.intercepts_, self.slopes_ = spin, a[order], b[order]
        self.table_ = _LineTable(self.intercepts_, self.slopes_, *self.grid_)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "table_"):
            raise InputError("OffsetLineBeams is not fitted: call fit (or fit_beam_model) first")

    def coverage(self, points: np.ndarray, labels: Optional[np.ndarray] = None) -> float:
        """Fraction of the points beyond ``min_range`` (every k-th, about ``n_sample``) lying
        within a quarter beam gap of their line: near 1 on the frames the lines were fitted
        on, lower on a scan they do not describe (about 0.5 for lines unrelated to it).
        ``labels``: this model's predictions for ``points``, if already made."""
        self._check_fitted()
        step = max(points.shape[0] // self.n_sample, 1)
        sub = points[::step]
        u, v = _line_coords(sub[:, 0], sub[:, 1], sub[:, 2], self.axis_offset_)
        lab = self.table_.assign(u, v) if labels is None else labels[::step]
        far = u < 1.0 / self.min_range
        if not far.any():
            return 0.0
        res = v[far] - self.intercepts_[lab[far]] - self.slopes_[lab[far]] * u[far]
        return float(np.mean(np.abs(res) < 0.25 * self.gap_))

    def predict(self, points: np.ndarray) -> np.ndarray:
        """Index (0 = lowest) of the nearest fitted line for every point (any frame of the
        sensor the lines were fitted on)."""
        self._check_fitted()
        x, y, z = (points[:, i] for i in range(3))
        u, v = _line_coords(x, y, z, self.axis_offset_)
        return self.table_.assign(u, v)


_MAX_REPAIRS = 4
_FIT_BANDS = 64  # range bands while fitting (labelling uses 128: boundaries exact to ~0.03 deg)
_CLIP = 0.5  # residuals are clipped at this fraction of the beam gap when costing a fit
_KEEP = 0.95  # a refitted move is kept when it cuts the clipped cost by 5 %
_TRY = 0.5  # a move is refitted when its split saves this fraction of what its drop costs


def _fit_lines(xyz, K, spin, min_range, max_slope, source):
    """One start of OffsetLineBeams.fit on one subsample: (axis, a, b, u_ref, grid, gap)."""
    u, v = _line_coords(*xyz, spin)
    a, b, u_ref, b_scan, gap = _hough_init(u, v, K, max_slope, source)
    v_lo, v_hi = _quantiles(v, [0.001, 0.999])
    grid = (1.0 / min_range, float(v_lo), float(v_hi), gap / 2)  # cells: half a beam gap
    a, b, spin = _refine(xyz, spin, a, b, u_ref, b_scan, gap, grid)
    for _ in range(_MAX_REPAIRS):
        repaired = _repair(xyz, spin, a, b, u_ref, b_scan, gap, grid)
        if repaired is None:
            break
        a, b, spin = repaired
    return spin, a, b, u_ref, grid, gap


_MIN_SEP = 0.2  # lasers closer than this fraction of the mean gap are not told apart
_SLOPE_PRIOR = 0.3  # how strongly a zenith region's slope is tied to the scan-wide slope


def _quantiles(values: np.ndarray, qs: Sequence[float]) -> np.ndarray:
    """np.quantile's default (linear) quantiles by one partition: np.quantile's fixed cost per
    call is several times the work on a fit's 8k-point samples."""
    pos = np.asarray(qs, dtype=np.float64) * (values.size - 1)
    below = np.floor(pos).astype(np.int64)
    above = np.minimum(below + 1, values.size - 1)
    part = np.partition(values, np.unique(np.concatenate([below, above])))
    return part[below] + (pos - below) * (part[above] - part[below])


def _line_coords(x: np.ndarray, y: np.ndarray, z: np.ndarray,
                 axis: Tuple[float, float]) -> Tuple[np.ndarray, np.ndarray]:
    """(1/d, z/d) with d the horizontal range from the spin axis (floored at 1 mm), in the
    inputs' precision (float32 scans stay float32: half the memory traffic)."""
    d = planar_norm(x - axis[0], y - axis[1])
    np.maximum(d, 1e-3, out=d)
    u = np.reciprocal(d, out=d)
    return u, z * u


def _axis_offset(x: np.ndarray, y: np.ndarray, z: np.ndarray, num_beams: int,
                 half: float = 0.3, steps: Tuple[float, ...] = (0.1, 0.04)) -> Tuple[float, float]:
    """Horizontal spin-axis offset (m) maximising zenith-histogram sharpness, coarse to fine
    (to a few cm: the line refinement finishes it by least squares); a sensor whose zenith
    shows no azimuth dependence stops after the coarse grid."""
    v = z / planar_norm(x, y)
    lo, hi = _quantiles(v, [0.002, 0.998])
    width = (hi - lo) / num_beams / 8
    pad = 0.1 * (hi - lo)
    n_bins = int((hi - lo + 2 * pad) / width) + 1
    cx = cy = 0.0
    extent = half
    for step in steps:  # each grid is centred, so the origin itself is a candidate
        g = step * np.arange(-round(extent / step), round(extent / step) + 1)
        ox = (cx + g[:, None] + 0.0 * g[None, :]).ravel()
        oy = (cy + 0.0 * g[:, None] + g[None, :]).ravel()
        d = planar_norm(x[None] - ox[:, None], y[None] - oy[:, None])
        idx = np.clip(((z[None] / d - lo + pad) / width).astype(np.int64), 0, n_bins - 1)
        idx += np.arange(ox.size)[:, None] * n_bins
        hist = np.bincount(idx.ravel(), minlength=ox.size * n_bins)
        hist = _box_sum(hist.reshape(ox.size, n_bins).astype(np.float64), 1)
        score = (hist * hist).sum(1)
        best = int(np.argmax(score))
        if best == ox.size // 2:
            break  # the centre is sharpest: what is left, the refinement's least squares fixes
        cx, cy = float(ox[best]), float(oy[best])
        extent = step
    return cx, cy


def _box_sum(A: np.ndarray, half: int) -> np.ndarray:
    """Sum over a sliding window of +-half bins along the last axis (clipped at the ends)."""
    n = A.shape[-1]
    cs = np.cumsum(A, axis=-1)
    # cumulative sums padded with zeros on the left and the total on the right: every window
    # is then one difference of two slices (fancy indexing costs several times more)
    ext = np.concatenate([np.zeros(A.shape[:-1] + (half + 1,)), cs,
                          np.repeat(cs[..., -1:], half, axis=-1)], axis=-1)
    return ext[..., 2 * half + 1:] - ext[..., :n]


def _peak_prominence(M: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Local maxima of a 1-D profile and their topographic prominence."""
    p = np.flatnonzero((M > np.r_[-np.inf, M[:-1]]) & (M >= np.r_[M[1:], -np.inf]))
    h, n = M[p], p.size
    idx = np.arange(n)
    valley = np.minimum.reduceat(M, p)  # min of M on [p_i, p_i+1)
    upper = idx[None, :] >= idx[:, None]
    between = np.minimum.accumulate(np.where(upper, valley[None, :], np.inf), axis=1)
    higher = h[None, :] > h[:, None]
    left = higher & (idx[None, :] < idx[:, None])
    right = higher & (idx[None, :] > idx[:, None])
    jl = np.where(left.any(1), n - 1 - np.argmax(left[:, ::-1], axis=1), -1)
    jr = np.where(right.any(1), np.argmax(right, axis=1), -1)
    lbase = np.where(jl >= 0, between[np.maximum(jl, 0), np.maximum(idx - 1, 0)],
                     np.minimum.accumulate(M)[p])
    rbase = np.where(jr >= 0, between[idx, np.maximum(jr - 1, 0)],
                     np.minimum.accumulate(M[::-1])[::-1][p])
    return p, h - np.maximum(lbase, rbase)


def _hough_init(u: np.ndarray, v: np.ndarray, K: int, max_slope: float, source: str,
                n_slopes: int = 31, oversample: int = 16, sharp_gaps: int = 2,
                smooth_gaps: int = 8, ramp_gaps: int = 2):
    """Initial lines (intercepts, slopes), the reference u, the scan-wide slope and beam gap."""
    v_lo, v_hi = _quantiles(v, [0.002, 0.998])
    gap = (v_hi - v_lo) / K
    u_ref = float(_quantiles(u, [0.5])[0])
    slopes = np.linspace(-max_slope, max_slope, n_slopes)
    # each zenith region is corrected about its own typical range, so that a wrong slope
    # blurs its beams without moving them (ground-hitting beams are seen at one range only)
    n_reg = max(K // smooth_gaps, 1)
    reg = np.clip(((v - v_lo) / (v_hi - v_lo) * n_reg).astype(np.int64), 0, n_reg - 1)
    cnt = np.bincount(reg, minlength=n_reg)
    seen = cnt > 0
    centres = v_lo + (np.arange(n_reg) + 0.5) * (v_hi - v_lo) / n_reg
    u_reg = np.bincount(reg, u, n_reg)[seen] / cnt[seen]
    du = u - np.interp(v, centres[seen], u_reg)
    ext = max_slope * float(_quantiles(np.abs(du), [0.99])[0])
    lo, width = v_lo - ext, gap / oversample
    n_bins = int(np.ceil((v_hi - v_lo + 2 * ext) / width))
    # float32 and two overflow bins per slope keep this, the costliest step, cheap
    scaled = ((v - lo) / width).astype(np.float32)
    vote = slice(0, max(u.size // 2, 16 * K))  # half the points choose the slopes
    cell = np.floor(scaled[None, vote] - (slopes / width).astype(np.float32)[:, None]
                    * du[vote].astype(np.float32)[None, :])
    cell = np.clip(cell, -1, n_bins).astype(np.int64)
    cell += 1 + np.arange(n_slopes)[:, None] * (n_bins + 2)
    votes = np.bincount(cell.ravel(), minlength=n_slopes * (n_bins + 2))
    votes = votes.reshape(n_slopes, n_bins + 2)[:, 1:-1]
    sharp = _box_sum(_box_sum(votes.astype(np.float64), 1) ** 2, sharp_gaps * oversample)
    b_scan = float(slopes[np.argmax(sharp.sum(1))])
    half = smooth_gaps * oversample
    # the slope that makes the zenith window around each bin sharpest (relative to the best)
    pref = _box_sum(sharp, half)
    pref = pref / np.maximum(pref.max(0), 1e-12)
    pref -= _SLOPE_PRIOR * np.abs(slopes - b_scan)[:, None] / max_slope
    # a moving average, not a step: a slope step inside one beam would split it in two peaks
    # weighted by the votes, so empty zenith (above and below the beams) has no say
    weight = votes.max(0).astype(np.float64)
    ramp = ramp_gaps * oversample  # short enough to keep the step between laser blocks
    slope_of_bin = (_box_sum(weight * slopes[np.argmax(pref, axis=0)], ramp)
                    / np.maximum(_box_sum(weight, ramp), 1e-12))
    b_point = np.full(u.size, b_scan)
    for _ in range(3):  # each point takes the slope of the zenith region it lands in
        j = np.clip(np.floor((v - b_point * du - lo) / width).astype(np.int64), 0, n_bins - 1)
        b_point = slope_of_bin[j]
    j = np.floor((v - b_point * du - lo) / width).astype(np.int64)
    inside = (j >= 0) & (j < n_bins)
    profile = _box_sum(np.bincount(j[inside], minlength=n_bins).astype(np.float64), 1)
    peaks, prominence = _peak_prominence(profile)
    # a peak within _MIN_SEP beam gaps of a more prominent one is a split beam, not a laser
    near = int(_MIN_SEP * oversample)
    lesser = np.zeros(peaks.size, dtype=bool)
    for shift in range(1, near + 1):
        close = peaks[shift:] - peaks[:-shift] <= near
        lesser[shift:] |= close & (prominence[:-shift] >= prominence[shift:])
        lesser[:-shift] |= close & (prominence[shift:] > prominence[:-shift])
    peaks, prominence = peaks[~lesser], prominence[~lesser]
    if peaks.size < K:
        raise InputError(f"{source}: found only {peaks.size} distinct zenith clusters, fewer "
                         f"than num_beams={K}")
    keep = np.sort(peaks[np.argsort(prominence)[::-1][:K]])
    nb = np.clip(keep[:, None] + np.arange(-1, 2)[None, :], 0, n_bins - 1)
    w = profile[nb]
    c = (w * (lo + (nb + 0.5) * width)).sum(1) / np.maximum(w.sum(1), 1e-12)
    b = slope_of_bin[keep]
    return c - b * np.interp(c, centres[seen], u_reg), b, u_ref, b_scan, gap


class _LineTable:
    """Exact nearest line per range band: the sorted midpoints between lines in each band.

    Bands are uniform in u / (u + u_c), so near points keep a band of their own. A (band,
    zenith-cell) table holds how many midpoints lie below each cell and the lowest midpoint in
    it: a point's rank is one comparison unless its cell holds two or more midpoints (lines
    closer than a cell: few points), which a searchsorted on the concatenated
    bands settles.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, u_c: float, v_lo: float, v_hi: float,
                 cell: float, n_bands: int = 128) -> None:
        t = (np.arange(n_bands) + 0.5) / n_bands
        values = a[None, :] + (u_c * t / (1 - t))[:, None] * b[None, :]
        self.order = np.argsort(values, axis=1)
        srt = np.take_along_axis(values, self.order, axis=1)
        mids = 0.5 * (srt[:, 1:] + srt[:, :-1])
        self.u_c, self.n_bands, self.cell = float(u_c), n_bands, float(cell)
        self.mmin = float(mids.min()) if mids.size else 0.0
        self.span = float(np.ptp(mids)) + 4 * self.cell if mids.size else 1.0
        self.flat = (mids - self.mmin + np.arange(n_bands)[:, None] * self.span).ravel()
        self.lo = float(v_lo) - self.cell
        self.n_v = int(np.ceil((float(v_hi) - self.lo) / self.cell)) + 1
        mcell = np.clip(np.floor((mids - self.lo) / self.cell).astype(np.int64), 0, self.n_v - 1)
        mcell = (mcell + np.arange(n_bands)[:, None] * self.n_v).ravel()  # sorted: mids are
        hist = np.bincount(mcell, minlength=n_bands * self.n_v).reshape(n_bands, self.n_v)
        self.below = (np.cumsum(hist, axis=1) - hist).ravel().astype(np.int32)
        first = np.flatnonzero(np.r_[True, mcell[1:] != mcell[:-1]]) if mcell.size else mcell
        self.lowest = np.full(n_bands * self.n_v, np.inf)
        self.lowest[mcell[first]] = mids.ravel()[first]
        self.multi = hist.ravel() > 1

    def assign(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        # in place and in 32 bits where it is safe: a 120k-point scan is labelled in a few ms
        t = u + self.u_c
        np.divide(u, t, out=t)
        t *= self.n_bands
        band = t.astype(np.int32)
        np.minimum(band, self.n_bands - 1, out=band)
        vc = v - self.lo
        vc *= 1.0 / self.cell
        cid = vc.astype(np.int32)
        np.clip(cid, 0, self.n_v - 1, out=cid)
        cid += band * np.int32(self.n_v)
        rank = self.below.take(cid)  # take: faster than fancy indexing on one core
        rank += self.lowest.take(cid) < v
        todo = np.flatnonzero(self.multi.take(cid))
        bt = band[todo].astype(np.int64)
        query = np.clip(v[todo] - self.mmin, -self.cell, self.span - self.cell) + bt * self.span
        rank[todo] = np.searchsorted(self.flat, query) - bt * (self.order.shape[1] - 1)
        band *= np.int32(self.order.shape[1])
        band += rank
        return self.order.ravel().take(band)


def _refine(xyz, axis, a, b, u_ref, b_scan, gap, grid, n_iter=6, trim=0.3, ridge=1e-4):
    """Alternate nearest-line assignment and trimmed per-line least squares, re-estimating
    the spin axis each round from the residuals' azimuth dependence. Each slope is lightly
    ridged towards the median slope of its firm neighbours (lines whose u-variance exceeds
    3 * ridge, i.e. whose data fix their slope), else towards the scan-wide slope: a beam
    seen at one range only (a ground ring) cannot fix its own slope, and two close lines
    with free slopes can settle crossed."""
    K = a.size
    x, y, z = xyz
    previous = None
    for _ in range(n_iter):
        u, v = _line_coords(x, y, z, axis)
        lab = _LineTable(a, b, *grid, n_bands=_FIT_BANDS).assign(u, v)
        if previous is not None and np.array_equal(lab, previous):
            break  # converged: the same assignment gives the same lines
        previous = lab
        res = v - a[lab] - b[lab] * u
        keep = np.abs(res) < trim * gap
        lab, uu, vv = lab[keep], u[keep], v[keep]
        n = np.bincount(lab, minlength=K).astype(np.float64)
        nz = np.maximum(n, 1)
        mu = np.bincount(lab, uu, K) / nz
        mv = np.bincount(lab, vv, K) / nz
        cuu = np.bincount(lab, uu * uu, K) / nz - mu * mu
        cuv = np.bincount(lab, uu * vv, K) / nz - mu * mv
        target = _neighbour_slope(b, a + b * u_ref, (n > 0) & (cuu > 3 * ridge), b_scan)
        b = np.where(n > 0, (cuv + ridge * target) / (cuu + ridge), b)
        a = np.where(n > 0, mv - b * mu, a)
        # an axis error s along the ray moves a point by -u (v - b u) s off its line
        # (cos, sin of the azimuth about the axis = (x - x0) u, (y - y0) u)
        g = -uu * uu * (vv - b[lab] * uu)
        gx, gy = g * (x[keep] - axis[0]), g * (y[keep] - axis[1])
        r = vv - a[lab] - b[lab] * uu
        sxx, sxy, syy = gx @ gx, gx @ gy, gy @ gy
        det = sxx * syy - sxy * sxy
        if det > 1e-12 * max(sxx * syy, 1e-300):  # else the azimuths cannot place the axis
            rx, ry = gx @ r, gy @ r
            axis = (float(axis[0] + (syy * rx - sxy * ry) / det),
                    float(axis[1] + (sxx * ry - sxy * rx) / det))
    return a, b, axis


def _neighbour_slope(b: np.ndarray, height: np.ndarray, firm: np.ndarray, fallback: float,
                     half: int = 2) -> np.ndarray:
    """Median slope of the firm lines among each line and its +-half neighbours in height,
    else ``fallback``: the lasers of one block share their offset, so a loose slope follows
    its firm neighbours, while the step between blocks survives."""
    order = np.argsort(height)
    idx = np.clip(np.arange(b.size)[:, None] + np.arange(-half, half + 1)[None, :], 0, b.size - 1)
    win = np.sort(np.where(firm[order][idx], b[order][idx], np.inf), axis=1)  # firm first
    count = firm[order][idx].sum(1)
    rows = np.arange(b.size)
    mid = 0.5 * (win[rows, np.maximum(count - 1, 0) // 2] + win[rows, count // 2 - (count == 0)])
    out = np.empty_like(b)
    out[order] = np.where(count > 0, mid, fallback)
    return out


def _cost(xyz, axis, a, b, grid):
    u, v = _line_coords(*xyz, axis)
    lab = _LineTable(a, b, *grid, n_bands=_FIT_BANDS).assign(u, v)
    return u, lab, v - a[lab] - b[lab] * u


def _repair(xyz, axis, a, b, u_ref, b_scan, gap, grid):
    """One split/drop move, chosen by cost: split the line whose two-way split saves the most,
    drop the line whose points cost the least extra on their neighbouring lines. None unless
    the split saves at least _TRY of what the drop costs and the refitted lines cut the
    clipped cost by 1 - _KEEP (a merged laser pair plus a split laser: 13-40 % on KITTI)."""
    K, clip = a.size, _CLIP * gap
    if K < 2:
        return None
    u, lab, res = _cost(xyz, axis, a, b, grid)
    c1 = np.minimum(np.abs(res), clip)
    # two-way split of every line at once: 2-means on the residuals, started at their sign
    thr = np.zeros(K)
    for _ in range(3):
        hi = res > thr[lab]
        n_hi = np.bincount(lab, hi, K)
        n_lo = np.bincount(lab, ~hi, K)
        m_hi = np.bincount(lab, res * hi, K) / np.maximum(n_hi, 1)
        m_lo = np.bincount(lab, res * ~hi, K) / np.maximum(n_lo, 1)
        thr = 0.5 * (m_hi + m_lo)
    split = np.minimum(np.minimum(np.abs(res - m_hi[lab]), np.abs(res - m_lo[lab])), clip)
    gain = np.bincount(lab, c1 - split, K)
    # dropping a line: its points go to the nearer of its neighbours (in height at u_ref)
    order = np.argsort(a + b * u_ref)
    rank = np.empty(K, dtype=np.int64)
    rank[order] = np.arange(K)
    # the outermost lines have one neighbour: it stands in for the missing one
    below = order[np.where(rank > 0, rank - 1, 1)]
    above = order[np.where(rank < K - 1, rank + 1, K - 2)]
    v = res + a[lab] + b[lab] * u
    lo, up = below[lab], above[lab]
    alt = np.minimum(np.abs(v - a[lo] - b[lo] * u), np.abs(v - a[up] - b[up] * u))
    loss = np.bincount(lab, np.minimum(alt, clip) - c1, K)
    split_line = int(np.argmax(gain))
    loss[split_line] = np.inf
    drop = int(np.argmin(loss))
    if not gain[split_line] > _TRY * loss[drop] or n_hi[split_line] == 0 or n_lo[split_line] == 0:
        return None
    a2, b2 = a.copy(), b.copy()
    a2[split_line] = a[split_line] + m_lo[split_line]
    a2[drop], b2[drop] = a[split_line] + m_hi[split_line], b[split_line]
    a2, b2, axis2 = _refine(xyz, axis, a2, b2, u_ref, b_scan, gap, grid, n_iter=3)
    if np.minimum(np.abs(_cost(xyz, axis2, a2, b2, grid)[2]), clip).sum() < _KEEP * c1.sum():
        return a2, b2, axis2
    return None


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
                   n_init: int = 3, source: str = "frames") -> OffsetLineBeams:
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
    return OffsetLineBeams(num_beams, seed=seed, n_init=n_init).fit(pooled, source)


def label_beams(points: np.ndarray, num_beams: int, method: str = "default", *,
                ring: np.ndarray | None = None, seed: int = 0, source: str = "points",
                model: OffsetLineBeams | None = None) -> np.ndarray:
    """Beam label per point (int64, input order, 0 = lowest beam) by the named method; with a
    ``model`` from ``fit_beam_model`` the default method only predicts (no fit per frame)."""
    name = METHOD_ALIASES.get(method, method)
    if name not in METHODS:
        raise InputError(f"unknown beam labelling method {method!r}; known: "
                         f"{sorted(set(METHODS) | set(METHOD_ALIASES))}")
    validate_points(points, source)
    _check_num_beams(num_beams, points.shape[0], source)
    if model is None:
        labels = METHODS[name](points, num_beams, ring, seed, source)
    elif name != "offset_lines":
        raise InputError(f"{source}: model= is a fitted offset_lines labeller; method={method!r} "
                         "cannot use it")
    elif model.num_beams != num_beams:
        raise InputError(f"{source}: model has num_beams={model.num_beams}, labelling asked "
                         f"for num_beams={num_beams}")
    else:
        labels = model.predict(points)
    _check_no_empty_beams(labels, num_beams, source, method)
    return labels
