"""Exact nearest-line assignment for the offset-lines labeller, vectorised by a lookup table.

A point (u, v) = (1/d, z/d) belongs to the line v = a_k + b_k u nearest to it. Lines may cross,
so the nearest one depends on the range: the table holds, per range band, the sorted midpoints
between the lines at the band's centre, and a (band, zenith-cell) index makes a point's rank one
comparison for nearly every point (a 120k-point scan is labelled in a few ms).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class LineGrid(NamedTuple):
    """Where a table's cells lie: bands uniform in u / (u + u_c), zenith cells of ``cell`` in v
    over [v_lo, v_hi] (points outside fall in the end cells)."""

    u_c: float
    v_lo: float
    v_hi: float
    cell: float


class NearestLineTable:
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
        """Index (into the lines as given) of the nearest line for every point (u, v)."""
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
