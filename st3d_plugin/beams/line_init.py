"""Where the offset-lines fit starts: the spin axis and one Hough-voted line per laser.

Both work on zenith histograms of a fit's subsample (8k points): the spin axis is the origin
shift that makes the histogram sharpest, the initial lines the most prominent peaks of the
histogram corrected by a per-region slope. The refinement (``offset_lines``) then only has to
polish lines that start near their lasers.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence, Tuple

import numpy as np

from st3d_plugin.beams.geometry import planar_norm
from st3d_plugin.errors import InputError

_MIN_SEP = 0.2  # lasers closer than this fraction of the mean gap are not told apart
_SLOPE_PRIOR = 0.3  # how strongly a zenith region's slope is tied to the scan-wide slope
_REACH = 0.1  # the vote's histogram reaches this fraction of the zenith span beyond its quantiles


class TooFewClusters(InputError):
    """The scan shows fewer distinct zenith clusters than the beams asked for (``found``)."""

    def __init__(self, message: str, found: int) -> None:
        super().__init__(message)
        self.found = found


class StartLines(NamedTuple):
    """The Hough vote's result: initial lines and the scale the refinement works at."""

    intercepts: np.ndarray  # a_k of v = a_k + b_k u, unsorted
    slopes: np.ndarray  # b_k
    u_ref: float  # the sample's median u (1/d): lines are ordered by their height there
    gap: float  # the mean beam gap in v


def quantiles(values: np.ndarray, qs: Sequence[float]) -> np.ndarray:
    """np.quantile's default (linear) quantiles by one partition: np.quantile's fixed cost per
    call is several times the work on a fit's 8k-point samples."""
    pos = np.asarray(qs, dtype=np.float64) * (values.size - 1)
    below = np.floor(pos).astype(np.int64)
    above = np.minimum(below + 1, values.size - 1)
    part = np.partition(values, np.unique(np.concatenate([below, above])))
    return part[below] + (pos - below) * (part[above] - part[below])


def axis_offset(x: np.ndarray, y: np.ndarray, z: np.ndarray, num_beams: int,
                half: float = 0.3, steps: Tuple[float, ...] = (0.1, 0.04)) -> Tuple[float, float]:
    """Horizontal spin-axis offset (m) maximising zenith-histogram sharpness, coarse to fine
    (to a few cm: the line refinement finishes it by least squares); a sensor whose zenith
    shows no azimuth dependence stops after the coarse grid."""
    v = z / planar_norm(x, y)
    lo, hi = quantiles(v, [0.002, 0.998])
    width = (hi - lo) / num_beams / 8
    pad = 0.1 * (hi - lo)
    n_bins = int((hi - lo + 2 * pad) / width) + 1
    cx = cy = 0.0
    extent = half
    for step in steps:  # each grid is centred, so the origin itself is a candidate
        g = step * np.arange(-round(extent / step), round(extent / step) + 1)
        ox = (cx + g[:, None] + 0.0 * g[None, :]).ravel()
        oy = (cy + 0.0 * g[:, None] + g[None, :]).ravel()
        d = planar_norm(x[None] - ox[:, None], y[None] - oy[:, None], scratch=True)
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


def hough_lines(u: np.ndarray, v: np.ndarray, K: int, max_slope: float, source: str,
                n_slopes: int = 31, oversample: int = 16, sharp_gaps: int = 2,
                smooth_gaps: int = 8, ramp_gaps: int = 2, fewer_ok: bool = False) -> StartLines:
    """One initial line per laser: the ``K`` most prominent peaks of the zenith histogram
    corrected by each zenith region's best slope (docs/beams_labelling.md, step 2). Fewer
    peaks than ``K`` raise ``TooFewClusters``, unless ``fewer_ok`` (a scan missing beams):
    then every peak starts a line."""
    v_lo, v_hi = quantiles(v, [0.002, 0.998])
    gap = (v_hi - v_lo) / K
    u_ref = float(quantiles(u, [0.5])[0])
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
    ext = max_slope * float(quantiles(np.abs(du), [0.99])[0])
    width = gap / oversample
    # sparse lasers beyond the quantiles (an ultra-wide sensor's top lasers: 5-15 points of
    # the sample) need bins of their own: the histogram reaches the sample's extremes, at most
    # _REACH of the span beyond the quantiles, in whole bins (the bins within stay put)
    reach = _REACH * (v_hi - v_lo)
    below = np.ceil(max(v_lo - max(float(v.min()), v_lo - reach), 0.0) / width)
    above = np.ceil(max(min(float(v.max()), v_hi + reach) - v_hi, 0.0) / width)
    lo = v_lo - ext - below * width
    n_bins = int(np.ceil((v_hi - v_lo + 2 * ext) / width) + below + above)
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
    if peaks.size < K and not (fewer_ok and peaks.size > 0):
        raise TooFewClusters(f"{source}: found only {peaks.size} distinct zenith clusters, "
                             f"fewer than num_beams={K} (a scan missing lasers is labelled "
                             "with the sensor's profile: --profile, label_with_profile)",
                             int(peaks.size))
    K = min(K, int(peaks.size))
    keep = np.sort(peaks[np.argsort(prominence)[::-1][:K]])
    nb = np.clip(keep[:, None] + np.arange(-1, 2)[None, :], 0, n_bins - 1)
    w = profile[nb]
    c = (w * (lo + (nb + 0.5) * width)).sum(1) / np.maximum(w.sum(1), 1e-12)
    b = slope_of_bin[keep]
    return StartLines(c - b * np.interp(c, centres[seen], u_reg), b, u_ref, gap)
