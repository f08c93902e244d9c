"""The default beam labeller: one line per laser in (1/d, z/d), fitted to the scan.

The fit starts from ``line_init`` (spin axis, Hough-voted lines), then alternates nearest-line
assignment (``line_table``) and per-line least squares, and repairs merged or split lasers by
split/drop moves; docs/beams_labelling.md has the method and the failures that shaped it.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from st3d_plugin.beams.geometry import horizontal_range, planar_norm
from st3d_plugin.beams.label_checks import check_num_beams
from st3d_plugin.beams.line_init import axis_offset, hough_lines, quantiles
from st3d_plugin.beams.line_table import LineGrid, NearestLineTable
from st3d_plugin.errors import InputError

_MAX_REPAIRS = 4
_FIT_BANDS = 64  # range bands while fitting (labelling uses 128: boundaries exact to ~0.03 deg)
_CLIP = 0.5  # residuals are clipped at this fraction of the beam gap when costing a fit
_KEEP = 0.95  # a refitted move is kept when it cuts the clipped cost by 5 %
_TRY = 0.5  # a move is refitted when its split saves this fraction of what its drop costs


class LineFit(NamedTuple):
    """One start's lines and the scale they were fitted at (what the refinement, the repair
    moves and the choice between starts pass on)."""

    axis: Tuple[float, float]  # horizontal spin-axis offset from the frame origin (m)
    intercepts: np.ndarray  # a_k of v = a_k + b_k u, in no particular order
    slopes: np.ndarray  # b_k
    u_ref: float  # a typical u (the sample's median): lines are compared in height there
    scan_slope: float  # the scan-wide slope: the ridge's target for a line without neighbours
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
       slopes lightly ridged towards their firm neighbours' median, spin axis re-estimated),
       then up to four split/drop moves chosen by cost (split the line whose two-way split
       saves most, drop the line whose points cost least on their neighbours), each kept
       only if the refitted lines cut the clipped residual by 5 %;
    4. restarts (``n_init``, default 1): fresh subsamples, the lowest clipped residual wins.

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
                 tilt: Optional[Tuple[float, float]] = None) -> None:
        self.num_beams = num_beams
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
        spin = axis_offset(*(c[:n_axis] for c in check), K)  # refined per start by _refine
        best: Optional[Tuple[float, LineFit]] = None
        for start in range(self.n_init):  # like KMeans' n_init: keep the lowest-cost start
            fitted = _fit_lines(check if start == 0 else draw(), K, spin, self.min_range,
                                self.max_slope, source)
            if self.n_init == 1:
                best = (0.0, fitted)
                break
            cost = np.minimum(np.abs(_cost(check, fitted)[2]), _CLIP * fitted.gap).sum()
            if best is None or cost < best[0]:
                best = (cost, fitted)
        fit = best[1]
        order = np.argsort(fit.intercepts + fit.slopes * fit.u_ref)  # lowest beam first
        self.axis_offset_, self.grid_, self.gap_ = fit.axis, fit.grid, fit.gap
        self.rotation_ = mount  # data frame -> level frame (R @ p); None for a level mount
        self.intercepts_, self.slopes_ = fit.intercepts[order], fit.slopes[order]
        self.table_ = NearestLineTable(self.intercepts_, self.slopes_, *self.grid_)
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
        u, v = _line_coords(*_rotate(tuple(sub[:, i] for i in range(3)),
                                     getattr(self, "rotation_", None)), self.axis_offset_)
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
               max_slope: float, source: str) -> LineFit:
    """One start of OffsetLineBeams.fit on one subsample: initial lines, refined, repaired."""
    u, v = _line_coords(*xyz, axis)
    start = hough_lines(u, v, K, max_slope, source)
    v_lo, v_hi = quantiles(v, [0.001, 0.999])
    grid = LineGrid(1.0 / min_range, float(v_lo), float(v_hi), start.gap / 2)  # half-gap cells
    fit = _refine(xyz, LineFit(axis, start.intercepts, start.slopes, start.u_ref,
                               start.scan_slope, start.gap, grid))
    for _ in range(_MAX_REPAIRS):
        repaired = _repair(xyz, fit)
        if repaired is None:
            break
        fit = repaired
    return fit


def _line_coords(x: np.ndarray, y: np.ndarray, z: np.ndarray,
                 axis: Tuple[float, float]) -> Tuple[np.ndarray, np.ndarray]:
    """(1/d, z/d) with d the horizontal range from the spin axis (floored at 1 mm), in the
    inputs' precision (float32 scans stay float32: half the memory traffic)."""
    d = planar_norm(x - axis[0], y - axis[1])
    np.maximum(d, 1e-3, out=d)
    u = np.reciprocal(d, out=d)
    return u, z * u


def _refine(xyz: Tuple[np.ndarray, ...], fit: LineFit, n_iter: int = 6, trim: float = 0.3,
            ridge: float = 1e-4) -> LineFit:
    """Alternate nearest-line assignment and trimmed per-line least squares, re-estimating
    the spin axis each round from the residuals' azimuth dependence. Each slope is lightly
    ridged towards the median slope of its firm neighbours (lines whose u-variance exceeds
    3 * ridge, i.e. whose data fix their slope), else towards the scan-wide slope: a beam
    seen at one range only (a ground ring) cannot fix its own slope, and two close lines
    with free slopes can settle crossed."""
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
        res = v - a[lab] - b[lab] * u
        keep = np.abs(res) < trim * gap
        lab, uu, vv = lab[keep], u[keep], v[keep]
        n = np.bincount(lab, minlength=K).astype(np.float64)
        nz = np.maximum(n, 1)
        mu = np.bincount(lab, uu, K) / nz
        mv = np.bincount(lab, vv, K) / nz
        cuu = np.bincount(lab, uu * uu, K) / nz - mu * mu
        cuv = np.bincount(lab, uu * vv, K) / nz - mu * mv
        firm = (n > 0) & (cuu > 3 * ridge)
        target = _neighbour_slope(b, a + b * fit.u_ref, firm, fit.scan_slope)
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
    return fit._replace(axis=axis, intercepts=a, slopes=b)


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


def _cost(xyz: Tuple[np.ndarray, ...], fit: LineFit
          ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, nearest line, residual v - a - b u) of every sample point under ``fit``."""
    a, b = fit.intercepts, fit.slopes
    u, v = _line_coords(*xyz, fit.axis)
    lab = NearestLineTable(a, b, *fit.grid, n_bands=_FIT_BANDS).assign(u, v)
    return u, lab, v - a[lab] - b[lab] * u


def _repair(xyz: Tuple[np.ndarray, ...], fit: LineFit) -> Optional[LineFit]:
    """One split/drop move, chosen by cost: split the line whose two-way split saves the most,
    drop the line whose points cost the least extra on their neighbouring lines. None unless
    the split saves at least _TRY of what the drop costs and the refitted lines cut the
    clipped cost by 1 - _KEEP (a merged laser pair plus a split laser: 13-40 % on KITTI)."""
    a, b, u_ref = fit.intercepts, fit.slopes, fit.u_ref
    K, clip = a.size, _CLIP * fit.gap
    if K < 2:
        return None
    u, lab, res = _cost(xyz, fit)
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
    trial = _refine(xyz, fit._replace(intercepts=a2, slopes=b2), n_iter=3)
    if np.minimum(np.abs(_cost(xyz, trial)[2]), clip).sum() < _KEEP * c1.sum():
        return trial
    return None
