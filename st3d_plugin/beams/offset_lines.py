"""The default beam labeller: one line per laser in (1/d, z/d), fitted to the scan.

The fit starts from ``line_init`` (spin axis, Hough-voted lines), then alternates nearest-line
assignment (``line_table``) and per-line least squares, and repairs merged or split lasers by
split/drop moves; docs/beams_labelling.md has the method and the failures that shaped it.
"""
from __future__ import annotations

from typing import List, NamedTuple, Optional, Tuple, Union

import numpy as np

from st3d_plugin.beams.geometry import horizontal_range, planar_norm
from st3d_plugin.beams.label_checks import check_num_beams
from st3d_plugin.beams.line_init import TooFewClusters, axis_offset, hough_lines, quantiles
from st3d_plugin.beams.line_table import LineGrid, NearestLineTable
from st3d_plugin.errors import InputError

_MAX_REPAIRS = 4
_FIT_BANDS = 64  # range bands while fitting (labelling uses 128: boundaries exact to ~0.03 deg)
_CLIP = 0.5  # residuals are clipped at this fraction of the beam gap when costing a fit
_KEEP = 0.95  # a refitted move is kept when it cuts the clipped cost by 5 %
_TRY = 0.5  # a move is refitted when its split saves this fraction of what its drop costs
_ALIAS = 8.0  # a line whose points cost this many times the median line's (per point) ...
_ALIAS_FLOOR = 0.02  # ... plus this fraction of the beam gap is re-sloped (``_reslope``)
NEAR_RANGE = 1.0  # the fit's range cut for close-range scans (m), see OffsetLineBeams.fit
_VOTE_RANGE = 3.0  # the range cut (m) for which the Hough vote's 31 slopes are fine enough


class LineFit(NamedTuple):
    """One start's lines and the scale they were fitted at (what the refinement, the repair
    moves and the choice between starts pass on)."""

    axis: Tuple[float, float]  # horizontal spin-axis offset from the frame origin (m)
    intercepts: np.ndarray  # a_k of v = a_k + b_k u, in no particular order
    slopes: np.ndarray  # b_k
    u_ref: float  # a typical u (the sample's median): lines are compared in height there
    prior: np.ndarray  # per line, its zenith region's voted slope (the ridge's fallback)
    gap: float  # the mean beam gap in v
    grid: LineGrid  # the nearest-line table's cells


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
       slopes lightly ridged towards their firm neighbours' median, else their region's
       voted slope; spin axis re-estimated), then up to four moves: split/drop chosen by cost
       (split the line whose two-way split saves most, drop the line whose points cost least
       on their neighbours), else a re-slope of the lines whose points cost far more than the
       median line's (a group of lasers seen at two ranges only, fitted with one wrong slope),
       each kept only if the refitted lines cut the clipped residual by 5 %;
    4. restarts (``n_init``, default 1): fresh subsamples, the lowest clipped residual wins;
    5. lines that describe no laser of their own (no points, or a laser split between two
       lines) are dropped: a scan that shows fewer beams than ``num_beams`` is refused,
       unless ``fewer_ok`` (``labelling.label_with_profile`` names the lines it keeps).

    A close-range scan whose returns beyond ``min_range`` show too few beams (an ultra-wide
    sensor's upward lasers under a ceiling) is fitted again beyond ``NEAR_RANGE``, with a
    Hough slope grid finer in proportion.

    Assignment is exact nearest-line per range band, vectorised with a (band, zenith-cell)
    lookup table, so lines may cross. Needs neither point order nor a ring column. The lasers'
    geometry is fixed per sensor: fit once (``fit_beam_model``, optionally on several frames)
    and ``predict`` later frames, which costs a few ms per frame.

    ``tilt``: the mount's (roll_deg, pitch_deg) from calibration when z is not the spin axis
    (data stored in a vehicle frame): scans are rotated into the level frame (``rotation_``)
    before the fit and before every prediction; None (default) and (0, 0) fit exactly as a level
    scan (docs/beams_labelling.md, "Tilted mounts").
    """

    def __init__(self, num_beams: int, seed: int = 0, n_init: int = 1, n_sample: int = 8192,
                 min_range: float = 3.0, max_slope: float = 0.6,
                 tilt: Optional[Tuple[float, float]] = None, fewer_ok: bool = False) -> None:
        self.num_beams = num_beams
        self.fewer_ok = fewer_ok  # fit fewer lines than num_beams where the scan shows fewer
        self.tilt = tilt
        self.seed = seed
        self.n_init = n_init
        self.n_sample = n_sample
        self.min_range = min_range
        self.max_slope = max_slope

    def fit(self, points: np.ndarray, source: str = "points") -> "OffsetLineBeams":
        K = self.num_beams
        check_num_beams(K, points.shape[0], source)
        if not self.min_range > 0:
            raise InputError(f"{source}: min_range={self.min_range!r} should be > 0")
        if not self.max_slope > 0:
            raise InputError(f"{source}: max_slope={self.max_slope!r} should be > 0")
        if isinstance(self.n_init, bool) or not isinstance(self.n_init, int) or self.n_init < 1:
            raise InputError(f"{source}: n_init={self.n_init!r} should be a positive integer")
        mount = mount_rotation(self.tilt, source)  # None unless a calibrated roll / pitch
        if mount is not None:  # in the level frame the scan is fitted as any level scan
            points = np.stack(_rotate(tuple(points[:, i] for i in range(3)), mount), axis=1)
        d = horizontal_range(points)
        # close-range scans (a garage, an ultra-wide sensor's upward lasers under a ceiling)
        # hold whole lasers within min_range: when the scan beyond it shows too few beams (too
        # few peaks or points, or fewer lines of their own), the fit is redone with the returns
        # beyond NEAR_RANGE (scans that fit at min_range fit exactly as before)
        ranges = [self.min_range] + ([NEAR_RANGE] if self.min_range > NEAR_RANGE else [])
        # per fit range: (beams it shows, its fit or the vote's refusal)
        shown: List[Tuple[int, Union[LineFit, TooFewClusters]]] = []
        for fit_range in ranges:
            try:
                fit = self._fit_pruned(points, d, fit_range, False, source)
            except TooFewClusters as exc:
                shown.append((exc.found, exc))
                continue
            if fit.intercepts.size >= K:
                break
            shown.append((fit.intercepts.size, fit))
        else:  # no fit range shows num_beams: the first of those that show the most
            best = int(np.argmax([count for count, _ in shown]))
            count, fit = shown[best]
            fit_range = ranges[best]
            if isinstance(fit, TooFewClusters) and (not self.fewer_ok or not count):
                raise fit
            if not self.fewer_ok:
                raise TooFewClusters(
                    f"{source}: the scan shows {count} beams, fewer than num_beams={K}: "
                    f"fitting {K} lines split a beam in two or left a line without points (a "
                    "scan missing lasers is labelled with the sensor's profile: --profile, "
                    "label_with_profile)", count)
            if isinstance(fit, TooFewClusters):
                fit = self._fit_pruned(points, d, fit_range, True, source)
        order = np.argsort(fit.intercepts + fit.slopes * fit.u_ref)  # lowest beam first
        self.fit_range_ = fit_range  # the range cut the lines were fitted beyond
        self.axis_offset_, self.grid_, self.gap_ = fit.axis, fit.grid, fit.gap
        self.rotation_ = mount  # data frame -> level frame (R @ p); None for a level mount
        self.intercepts_, self.slopes_ = fit.intercepts[order], fit.slopes[order]
        self.table_ = NearestLineTable(self.intercepts_, self.slopes_, *self.grid_)
        return self

    def _fit_pruned(self, points: np.ndarray, d: np.ndarray, min_range: float,
                    fewer_ok: bool, source: str) -> LineFit:
        """``_fit_at``'s lines without those that describe no laser of their own (a laser
        fitted by two lines, a line without points: ``_prune_lines``)."""
        fit, sample, scored = self._fit_at(points, d, min_range, fewer_ok, source)
        return _prune_lines(sample, fit, scored)

    def _fit_at(self, points: np.ndarray, d: np.ndarray, min_range: float, fewer_ok: bool,
                source: str) -> Tuple[LineFit, Tuple[np.ndarray, ...], Optional[Tuple]]:
        """The best of ``n_init`` starts on subsamples of the points beyond ``min_range``
        (``fewer_ok``: fewer lines than num_beams where the scan shows fewer), the subsample
        that ranked them and the winner's ``_cost`` on it (None where not computed)."""
        K = self.num_beams
        far = np.flatnonzero(d > min_range)
        if far.size < 4 * K:
            raise TooFewClusters(f"{source}: only {far.size} points lie beyond min_range="
                                 f"{min_range} m, too few to fit num_beams={K} beams", 0)
        rng = np.random.default_rng(self.seed)

        def draw() -> Tuple[np.ndarray, ...]:
            pick = far[rng.integers(0, far.size, self.n_sample)]
            return tuple(points[pick, i].astype(np.float64) for i in range(3))

        check = draw()  # the first start's sample, and the sample that ranks all starts
        n_axis = max(self.n_sample // 8, 16 * K)
        spin = axis_offset(*(c[:n_axis] for c in check), K)  # refined per start by _refine
        best: Optional[Tuple[float, LineFit, Tuple]] = None
        for start in range(self.n_init):  # like KMeans' n_init: keep the lowest-cost start
            fitted, scored = _fit_lines(check if start == 0 else draw(), K, spin, min_range,
                                        self.max_slope, source, fewer_ok)
            if self.n_init == 1:
                return fitted, check, scored
            scored = _cost(check, fitted)
            cost = np.minimum(np.abs(scored[2]), _CLIP * fitted.gap).sum()
            if best is None or cost < best[0]:
                best = (cost, fitted, scored)
        return best[1], check, best[2]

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
        u, v = _line_coords(*_rotate(tuple(sub[:, i] for i in range(3)),
                                     getattr(self, "rotation_", None)), self.axis_offset_)
        lab = self.table_.assign(u, v) if labels is None else labels[::step]
        far = u < 1.0 / getattr(self, "fit_range_", self.min_range)
        if not far.any():
            return 0.0
        res = v[far] - self.intercepts_[lab[far]] - self.slopes_[lab[far]] * u[far]
        return float(np.mean(np.abs(res) < 0.25 * self.gap_))

    def line_coords(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(u, v) = (1/d, z/d) of every point in float64, in the fitted level frame about the
        fitted spin axis: the plane in which each laser's returns lie on one line."""
        self._check_fitted()
        return _line_coords(*_rotate(tuple(points[:, i].astype(np.float64) for i in range(3)),
                                     getattr(self, "rotation_", None)), self.axis_offset_)

    def line_centres(self, points: np.ndarray, labels: np.ndarray, *,
                     coords: Optional[Tuple[np.ndarray, np.ndarray]] = None
                     ) -> Tuple[np.ndarray, ...]:
        """Per fitted line, the mean (u, v) = (1/d, z/d) of its points beyond the fit's range
        cut that lie within _CLIP beam gaps of it (NaN for a line without such points): where
        the data pin the line, even when it is seen at one range only (a ground ring), whose
        intercept and slope are not. The points of lasers too sparse for a line of their own
        go to the nearest line and would pull its mean off. ``coords``: ``line_coords(points)``
        if already computed."""
        self._check_fitted()
        u, v = self.line_coords(points) if coords is None else coords
        res = v - self.intercepts_[labels] - self.slopes_[labels] * u
        on = u < 1.0 / getattr(self, "fit_range_", self.min_range)
        on &= np.abs(res) < _CLIP * self.gap_
        K = self.intercepts_.size
        n = np.bincount(labels[on], minlength=K).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (np.bincount(labels[on], u[on], K) / n, np.bincount(labels[on], v[on], K) / n)

    def predict(self, points: np.ndarray) -> np.ndarray:
        """Index (0 = lowest) of the nearest fitted line for every point (any frame of the
        sensor the lines were fitted on)."""
        self._check_fitted()
        x, y, z = _rotate(tuple(points[:, i] for i in range(3)), getattr(self, "rotation_", None))
        u, v = _line_coords(x, y, z, self.axis_offset_)
        return self.table_.assign(u, v)


def mount_rotation(tilt: Optional[Tuple[float, float]], source: str = "points"
                   ) -> Optional[np.ndarray]:
    """The rotation (3x3, R @ p) from the data frame to the sensor's level frame for a
    calibrated mount ``tilt = (roll_deg, pitch_deg)``: data = Ry(pitch) Rx(roll) sensor
    (roll about x, then pitch about y), so R = (Ry Rx)^T. None for ``None`` and a zero tilt
    (level frames are fitted exactly as before)."""
    if tilt is None:
        return None
    if isinstance(tilt, str):
        raise InputError(f"{source}: tilt={tilt!r} should be None or (roll_deg, pitch_deg)")
    try:
        roll, pitch = (float(t) for t in tilt)
    except (TypeError, ValueError):
        raise InputError(f"{source}: tilt={tilt!r} should be None or (roll_deg, pitch_deg)"
                         ) from None
    if not (np.isfinite(roll) and np.isfinite(pitch) and abs(roll) <= 45 and abs(pitch) <= 45):
        raise InputError(f"{source}: tilt={tilt!r}: roll and pitch should be finite degrees "
                         "within +-45")
    if roll == 0.0 and pitch == 0.0:
        return None
    p, r = np.radians(pitch), np.radians(roll)
    Ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(r), -np.sin(r)], [0.0, np.sin(r), np.cos(r)]])
    return (Ry @ Rx).T


def _rotate(xyz: Tuple[np.ndarray, ...], rotation: Optional[np.ndarray]
            ) -> Tuple[np.ndarray, ...]:
    """x, y, z in the level frame (R @ p), in the inputs' precision; unchanged without R."""
    if rotation is None:
        return xyz
    R = rotation.astype(xyz[0].dtype)
    return tuple(R[i, 0] * xyz[0] + R[i, 1] * xyz[1] + R[i, 2] * xyz[2] for i in range(3))


def _fit_lines(xyz: Tuple[np.ndarray, ...], K: int, axis: Tuple[float, float], min_range: float,
               max_slope: float, source: str, fewer_ok: bool = False
               ) -> Tuple[LineFit, Optional[Tuple]]:
    """One start of OffsetLineBeams.fit on one subsample: initial lines, refined, repaired by
    split/drop and re-slope moves (``fewer_ok``: fewer than K lines where the sample shows
    fewer, see ``hough_lines``), and its ``_cost`` on ``xyz`` (None for a single line)."""
    u, v = _line_coords(*xyz, axis)
    # a slope step moves a point at the range cut by (step / min_range): the grid that is fine
    # enough at 3 m is made finer in proportion for a nearer cut (close-range scans)
    n_slopes = 1 + 2 * int(np.ceil(15 * max(_VOTE_RANGE / min_range, 1.0)))
    start = hough_lines(u, v, K, max_slope, source, n_slopes=n_slopes, fewer_ok=fewer_ok)
    v_lo, v_hi = quantiles(v, [0.001, 0.999])
    grid = LineGrid(1.0 / min_range, float(v_lo), float(v_hi), start.gap / 2)  # half-gap cells
    fit = _refine(xyz, LineFit(axis, start.intercepts, start.slopes, start.u_ref,
                               start.slopes, start.gap, grid))
    scored = None
    for _ in range(_MAX_REPAIRS):
        moved, scored = _repair(xyz, fit, scored)
        if moved is None:
            moved, scored = _reslope(xyz, fit, scored)
        if moved is None:
            break
        fit = moved
    return fit, scored


def _prune_lines(xyz: Tuple[np.ndarray, ...], fit: LineFit, scored: Optional[Tuple] = None,
                 close: float = 0.2, rare: float = 0.01, reach: int = 2) -> LineFit:
    """The fit without lines that describe no laser of their own, judged on a sample ``xyz``:
    lines holding almost no points (under ``rare`` of the median line's) and duplicates (most
    of a line's points lie within ``close`` beam gaps of another kept line too, one of the
    ``reach`` nearest in height on either side; the smaller line goes first). A scan with fewer
    lasers than lines splits a laser between two lines or leaves a line without points.
    ``scored``: ``_cost(xyz, fit)``, if already computed."""
    a, b = fit.intercepts, fit.slopes
    K = a.size
    if K < 2:
        return fit
    u, lab, res = _cost(xyz, fit) if scored is None else scored
    count = np.bincount(lab, minlength=K)
    keep = count >= max(rare * np.median(count), 1)
    order = np.argsort(a + b * fit.u_ref)
    rank = np.empty(K, dtype=np.int64)
    rank[order] = np.arange(K)
    steps = np.r_[np.arange(-reach, 0), np.arange(1, reach + 1)]
    # the usual case, cheaply: every line holds points and its neighbours lie apart from it
    # where its points are (a split laser's two lines lie together there)
    u_mean = np.bincount(lab, u, K) / np.maximum(count, 1)
    pair = order[np.clip(rank[:, None] + steps[None, :], 0, K - 1)]  # (lines, 2 reach)
    apart = np.abs(a[pair] - a[:, None] + (b[pair] - b[:, None]) * u_mean[:, None])
    apart[pair == np.arange(K)[:, None]] = np.inf
    if keep.all() and apart.min() > 2 * close * fit.gap:
        return fit
    v = res + a[lab] + b[lab] * u
    nb = order[np.clip(rank[lab][:, None] + steps[None, :], 0, K - 1)]  # (points, 2 reach)
    near = np.abs(v[:, None] - a[nb] - b[nb] * u[:, None]) < close * fit.gap
    near &= nb != lab[:, None]
    shared = np.bincount(lab, near.any(1), K) / np.maximum(count, 1)
    if keep.all() and not np.any(shared > 0.5):
        return fit  # the usual case: every line a laser of its own
    by_line = np.argsort(lab, kind="stable")
    bounds = np.r_[0, np.cumsum(count)]
    for k in np.argsort(count, kind="stable"):  # a loop over lines, the smallest first
        if not keep[k] or count[k] == 0:
            continue
        mine = by_line[bounds[k]:bounds[k + 1]]
        if np.mean((near[mine] & keep[nb[mine]]).any(1)) > 0.5:
            keep[k] = False
    if keep.all():
        return fit
    return _refine(xyz, fit._replace(intercepts=a[keep], slopes=b[keep], prior=fit.prior[keep]),
                   n_iter=3)


def _line_coords(x: np.ndarray, y: np.ndarray, z: np.ndarray,
                 axis: Tuple[float, float]) -> Tuple[np.ndarray, np.ndarray]:
    """(1/d, z/d) with d the horizontal range from the spin axis (floored at 1 mm), in the
    inputs' precision (float32 scans stay float32: half the memory traffic)."""
    d = planar_norm(x - axis[0], y - axis[1], scratch=True)
    np.maximum(d, 1e-3, out=d)
    u = np.reciprocal(d, out=d)
    return u, z * u


def _refine(xyz: Tuple[np.ndarray, ...], fit: LineFit, n_iter: int = 6, trim: float = 0.5,
            ridge: float = 1e-4) -> LineFit:
    """Alternate nearest-line assignment and trimmed per-line least squares, re-estimating
    the spin axis each round from the residuals' azimuth dependence. Each slope is lightly
    ridged towards the median slope of its firm neighbours (lines whose u-variance exceeds
    3 * ridge, i.e. whose data fix their slope), else towards its zenith region's voted
    slope (``LineFit.prior``): a beam seen at one range only (a ground ring) cannot fix its
    own slope, and two close lines with free slopes can settle crossed."""
    axis, a, b, gap = fit.axis, fit.intercepts, fit.slopes, fit.gap
    K = a.size
    x, y, z = xyz
    previous = None
    for _ in range(n_iter):
        u, v = _line_coords(x, y, z, axis)
        lab = NearestLineTable(a, b, *fit.grid, n_bands=_FIT_BANDS).assign(u, v)
        if previous is not None and np.array_equal(lab, previous):
            break  # converged: the same assignment gives the same lines
        previous = lab
        res = v - a.take(lab) - b.take(lab) * u  # take: faster than fancy indexing
        keep = np.flatnonzero(np.abs(res) < trim * gap)
        lab, uu, vv = lab.take(keep), u.take(keep), v.take(keep)
        n = np.bincount(lab, minlength=K).astype(np.float64)
        nz = np.maximum(n, 1)
        mu = np.bincount(lab, uu, K) / nz
        mv = np.bincount(lab, vv, K) / nz
        cuu = np.bincount(lab, uu * uu, K) / nz - mu * mu
        cuv = np.bincount(lab, uu * vv, K) / nz - mu * mv
        firm = (n > 0) & (cuu > 3 * ridge)
        target = _neighbour_slope(b, a + b * fit.u_ref, firm, fit.prior)
        b = np.where(n > 0, (cuv + ridge * target) / (cuu + ridge), b)
        a = np.where(n > 0, mv - b * mu, a)
        # an axis error s along the ray moves a point by -u (v - b u) s off its line
        # (cos, sin of the azimuth about the axis = (x - x0) u, (y - y0) u)
        b_lab = b.take(lab)
        g = -uu * uu * (vv - b_lab * uu)
        gx, gy = g * (x.take(keep) - axis[0]), g * (y.take(keep) - axis[1])
        r = vv - a.take(lab) - b_lab * uu
        sxx, sxy, syy = gx @ gx, gx @ gy, gy @ gy
        det = sxx * syy - sxy * sxy
        if det > 1e-12 * max(sxx * syy, 1e-300):  # else the azimuths cannot place the axis
            rx, ry = gx @ r, gy @ r
            axis = (float(axis[0] + (syy * rx - sxy * ry) / det),
                    float(axis[1] + (sxx * ry - sxy * rx) / det))
    return fit._replace(axis=axis, intercepts=a, slopes=b)


def _neighbour_slope(b: np.ndarray, height: np.ndarray, firm: np.ndarray,
                     fallback: np.ndarray, half: int = 2) -> np.ndarray:
    """Median slope of the firm lines among each line and its +-half neighbours in height,
    else the median ``fallback`` slope (zenith regions' voted slopes) of the 2 half + 1 lines
    nearest in height: the lasers of one block share their offset, so a loose slope follows
    its firm neighbours, while the step between blocks survives; ground rings, each seen at
    one range, with no firm line near follow the vote of their region, not the scan-wide
    slope (the other block's on an HDL-64E in a yard), and the median keeps two lines over
    one sparse laser alike."""
    order = np.argsort(height)
    idx = np.clip(np.arange(b.size)[:, None] + np.arange(-half, half + 1)[None, :], 0, b.size - 1)
    win = np.sort(np.where(firm[order][idx], b[order][idx], np.inf), axis=1)  # firm first
    count = firm[order][idx].sum(1)
    rows = np.arange(b.size)
    mid = 0.5 * (win[rows, np.maximum(count - 1, 0) // 2] + win[rows, count // 2 - (count == 0)])
    # the fallback's median over the 2 half + 1 nearest lines (shifted inwards at the ends,
    # where a clipped window would repeat the outermost line's own vote)
    first = np.clip(np.arange(b.size) - half, 0, max(b.size - 2 * half - 1, 0))
    near = np.minimum(first[:, None] + np.arange(2 * half + 1)[None, :], b.size - 1)
    out = np.empty_like(b)
    out[order] = np.where(count > 0, mid, np.sort(fallback[order][near], axis=1)[:, half])
    return out


def _between(values: np.ndarray, good: np.ndarray) -> np.ndarray:
    """For lines in height order, ``values`` interpolated by rank between the nearest lines
    below and above with ``good`` set (the nearest one's value at either end; at least one
    line must be good)."""
    K = values.size
    ranks = np.arange(K)
    below = np.maximum.accumulate(np.where(good, ranks, -1))
    above = np.minimum.accumulate(np.where(good, ranks, K)[::-1])[::-1]
    w = np.where(below < 0, 1.0, np.where(above >= K, 0.0,
                                          (ranks - below) / np.maximum(above - below, 1)))
    return (1 - w) * values.take(np.maximum(below, 0)) + w * values.take(np.minimum(above, K - 1))


def _cost(xyz: Tuple[np.ndarray, ...], fit: LineFit
          ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, nearest line, residual v - a - b u) of every sample point under ``fit``."""
    a, b = fit.intercepts, fit.slopes
    u, v = _line_coords(*xyz, fit.axis)
    lab = NearestLineTable(a, b, *fit.grid, n_bands=_FIT_BANDS).assign(u, v)
    return u, lab, v - a.take(lab) - b.take(lab) * u


def _clipped_cost(xyz: Tuple[np.ndarray, ...], fit: LineFit, scored: Optional[Tuple]
                  ) -> Tuple[Tuple, float, np.ndarray]:
    """(``_cost(xyz, fit)``, reused when given as ``scored``; the clip distance; each sample
    point's residual clipped to it): what every move weighs."""
    if scored is None:
        scored = _cost(xyz, fit)
    clip = _CLIP * fit.gap
    return scored, clip, np.minimum(np.abs(scored[2]), clip)


def _repair(xyz: Tuple[np.ndarray, ...], fit: LineFit, scored: Optional[Tuple] = None
            ) -> Tuple[Optional[LineFit], Optional[Tuple]]:
    """One split/drop move, chosen by cost: split the line whose two-way split saves the most,
    drop the line whose points cost the least extra on their neighbouring lines. None unless
    the split saves at least _TRY of what the drop costs and the refitted lines cut the
    clipped cost by 1 - _KEEP (a merged laser pair plus a split laser: 13-40 % on KITTI).
    ``scored``: ``_cost(xyz, fit)``, if already computed. Also returns the ``_cost`` of the
    fit it returns (the moved one, else ``fit``; None for a single line)."""
    a, b, u_ref = fit.intercepts, fit.slopes, fit.u_ref
    K = a.size
    if K < 2:
        return None, None
    scored, clip, c1 = _clipped_cost(xyz, fit, scored)
    u, lab, res = scored
    # two-way split of every line at once: 2-means on the residuals, started at their sign
    thr = np.zeros(K)
    for _ in range(3):
        hi = res > thr.take(lab)
        n_hi = np.bincount(lab, hi, K)
        n_lo = np.bincount(lab, ~hi, K)
        m_hi = np.bincount(lab, res * hi, K) / np.maximum(n_hi, 1)
        m_lo = np.bincount(lab, res * ~hi, K) / np.maximum(n_lo, 1)
        thr = 0.5 * (m_hi + m_lo)
    split = np.minimum(np.minimum(np.abs(res - m_hi.take(lab)), np.abs(res - m_lo.take(lab))),
                       clip)
    gain = np.bincount(lab, c1 - split, K)
    # dropping a line: its points go to the nearer of its neighbours (in height at u_ref)
    order = np.argsort(a + b * u_ref)
    rank = np.empty(K, dtype=np.int64)
    rank[order] = np.arange(K)
    # the outermost lines have one neighbour: it stands in for the missing one
    below = order[np.where(rank > 0, rank - 1, 1)]
    above = order[np.where(rank < K - 1, rank + 1, K - 2)]
    v = res + a.take(lab) + b.take(lab) * u
    lo, up = below.take(lab), above.take(lab)
    alt = np.minimum(np.abs(v - a[lo] - b[lo] * u), np.abs(v - a[up] - b[up] * u))
    loss = np.bincount(lab, np.minimum(alt, clip) - c1, K)
    split_line = int(np.argmax(gain))
    loss[split_line] = np.inf
    drop = int(np.argmin(loss))
    if not gain[split_line] > _TRY * loss[drop] or n_hi[split_line] == 0 or n_lo[split_line] == 0:
        return None, scored
    a2, b2, prior2 = a.copy(), b.copy(), fit.prior.copy()
    a2[split_line] = a[split_line] + m_lo[split_line]
    a2[drop], b2[drop] = a[split_line] + m_hi[split_line], b[split_line]
    prior2[drop] = fit.prior[split_line]
    return _kept(xyz, fit._replace(intercepts=a2, slopes=b2, prior=prior2), c1.sum(), clip,
                 scored)


def _kept(xyz: Tuple[np.ndarray, ...], moved: LineFit, cost: float, clip: float,
          scored: Tuple) -> Tuple[Optional[LineFit], Tuple]:
    """A move's lines refitted, and their ``_cost``, when they cut the clipped ``cost`` of
    the fit they came from by 1 - _KEEP; else (None, ``scored``: that fit's ``_cost``)."""
    trial = _refine(xyz, moved, n_iter=3)
    trial_scored = _cost(xyz, trial)
    if np.minimum(np.abs(trial_scored[2]), clip).sum() < _KEEP * cost:
        return trial, trial_scored
    return None, scored


def _reslope(xyz: Tuple[np.ndarray, ...], fit: LineFit, scored: Optional[Tuple] = None
             ) -> Tuple[Optional[LineFit], Optional[Tuple]]:
    """Lines fitted with a wrong slope re-sloped from their well-fitted neighbours, refitted,
    and kept when that cuts the clipped cost by 1 - _KEEP (returns as ``_repair``).

    A group of lasers seen at two ranges only (a wall far away, parked cars near) can settle
    with one common wrong slope, each line through laser k far away and laser k + 1 near
    (an alias): moving one line alone costs more, so the refinement stays there. Its lines'
    points cost far more than the median line's (those between the two ranges lie between
    lines): each such line takes the slope interpolated (in height order) between the nearest
    lines below and above that fit well, keeping its height where its points are."""
    a, b = fit.intercepts, fit.slopes
    K = a.size
    if K < 3:
        return None, scored
    scored, clip, c1 = _clipped_cost(xyz, fit, scored)
    u, lab, res = scored
    n = np.maximum(np.bincount(lab, minlength=K), 1)
    per_point = np.bincount(lab, c1, K) / n
    bad = per_point > _ALIAS * np.median(per_point) + _ALIAS_FLOOR * fit.gap
    if not bad.any() or bad.all():
        return None, scored  # the usual case: every line fits its points
    order = np.argsort(a + b * fit.u_ref)
    target = np.empty(K)
    target[order] = _between(b[order], ~bad[order])
    b2 = np.where(bad, target, b)
    u_mean = np.bincount(lab, u, K) / n
    a2 = a + (b - b2) * u_mean  # the same height where the line's points are
    return _kept(xyz, fit._replace(intercepts=a2, slopes=b2), c1.sum(), clip, scored)
