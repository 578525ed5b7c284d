"""Fast, deterministic k-means on 1-D depth values (paper eq. 9), pure numpy.

In one dimension a k-means partition is a set of k contiguous intervals, so the values are first binned into
a histogram (``bins`` bins over their range, each bin carrying its exact count and sum) and the *optimal*
k-means partition of the weighted bin means is found by dynamic programming over the bins (no initialisation,
no restarts, the same answer every time). ``kmeans_1d_lloyd`` is the classic Lloyd iteration from quantile
initial centres, kept for comparison and for callers who want exactly the paper's procedure.

Both return ``Clusters1D``: the centres in ascending depth, their pixel counts and the thresholds between
neighbouring clusters, so that labelling any value is one ``np.searchsorted``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["Clusters1D", "kmeans_1d", "kmeans_1d_lloyd"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class Clusters1D:
    """A 1-D partition: ``centres`` ascending (k',), ``counts`` (k',), ``upper`` thresholds (k'-1,).

    Cluster ``i`` holds the values ``v`` with ``upper[i-1] < v <= upper[i]``. k' may be smaller than the k
    asked for when the values have fewer distinct levels.
    """

    centres: F64
    counts: I64
    stds: F64
    upper: F64

    @property
    def k(self) -> int:
        return int(self.centres.shape[0])

    def labels(self, values: npt.ArrayLike) -> I64:
        """The cluster index of each value (same shape)."""
        return np.searchsorted(self.upper, np.asarray(values), side="left").astype(np.intp)


def _histogram(values: npt.NDArray[np.floating], bins: int) -> tuple[F64, F64, F64, float, float]:
    v = np.asarray(values, dtype=np.float64).ravel()
    lo = float(v.min())
    hi = float(v.max())
    if not hi > lo:
        return np.array([float(v.size)]), np.array([0.0]), np.array([0.0]), lo, 0.0
    width = (hi - lo) / bins
    q = np.minimum(((v - lo) / width).astype(np.intp), bins - 1)
    cnt = np.bincount(q, minlength=bins).astype(np.float64)
    s1: F64 = np.bincount(q, weights=v - lo, minlength=bins).astype(np.float64)
    s2: F64 = np.bincount(q, weights=(v - lo) ** 2, minlength=bins).astype(np.float64)
    nz = cnt > 0
    return cnt[nz], s1[nz], s2[nz], lo, width


def _finish(cnt: F64, s1: F64, s2: F64, lo: float, starts: list[int]) -> Clusters1D:
    """Clusters from contiguous runs of bins starting at ``starts`` (ascending, starts[0] == 0)."""
    idx = np.asarray(starts, dtype=np.intp)
    n = np.add.reduceat(cnt, idx)
    m = np.add.reduceat(s1, idx) / n
    var = np.maximum(np.add.reduceat(s2, idx) / n - m * m, 0.0)
    # a value between the last bin of one cluster and the first of the next goes to the nearer bin mean
    bin_mean = s1 / cnt
    b = idx[1:]
    upper = lo + 0.5 * (bin_mean[b - 1] + bin_mean[b])
    return Clusters1D(lo + m, np.rint(n).astype(np.intp), np.sqrt(var), upper)


_LOWER: dict[int, npt.NDArray[np.bool_]] = {}


def _lower(n: int) -> npt.NDArray[np.bool_]:
    """Strictly lower-triangular mask (cached)."""
    m = _LOWER.get(n)
    if m is None:
        m = _LOWER[n] = np.tri(n, n, -1, dtype=bool)
    return m


def kmeans_1d(values: npt.NDArray[np.floating], k: int, bins: int = 64) -> Clusters1D:
    """Globally optimal k-means of the binned values (dynamic programming over the non-empty bins).

    Cost: one pass over the values (binning) plus O(k * b^2) on at most ``bins`` bins, a few tens of
    microseconds for the default 64 bins. The bin width limits where a boundary can fall, not the centres,
    which are exact means of the values assigned.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    v = np.asarray(values)
    if v.size == 0:
        raise ValueError("kmeans_1d needs at least one value")
    cnt, s1, s2, lo, _ = _histogram(v, bins)
    n = cnt.shape[0]
    k = min(k, n)
    if k == 1:
        return _finish(cnt, s1, s2, lo, [0])
    x = s1 / cnt  # bin means (relative to lo)
    # prefix sums of weights, weighted sums and weighted squares of the bin means
    W = np.concatenate([[0.0], np.cumsum(cnt)])
    S = np.concatenate([[0.0], np.cumsum(cnt * x)])
    Q = np.concatenate([[0.0], np.cumsum(cnt * x * x)])
    # cost[i, j]: sum of squared deviations of bins i..j about their mean (inf for i > j)
    wij = W[None, 1:] - W[:-1, None]
    sij = S[None, 1:] - S[:-1, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = (Q[None, 1:] - Q[:-1, None]) - sij * sij / wij
    cost[_lower(n)] = np.inf
    np.maximum(cost, 0.0, out=cost)
    D = cost[0].copy()  # D[j]: best cost of bins 0..j in m clusters
    back = np.zeros((k, n), dtype=np.intp)
    cols = np.arange(n)
    for m in range(1, k):
        prev = np.empty(n)
        prev[0] = np.inf
        prev[1:] = D[:-1]  # prev[i] = D_{m-1}[i-1]
        if m == k - 1:  # the last stage only needs the last bin
            tot_last = prev + cost[:, n - 1]
            back[m, n - 1] = int(np.argmin(tot_last))
            break
        tot = prev[:, None] + cost  # (i, j)
        arg = np.argmin(tot, axis=0)
        D = tot[arg, cols]
        back[m] = arg
    starts = [0] * k
    end = n - 1
    for m in range(k - 1, 0, -1):
        st = int(back[m, end])
        starts[m] = st
        end = st - 1
    return _finish(cnt, s1, s2, lo, starts)


def kmeans_1d_lloyd(values: npt.NDArray[np.floating], k: int, iters: int = 12, bins: int = 512) -> Clusters1D:
    """Lloyd's k-means on the binned values from quantile initial centres (deterministic)."""
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    v = np.asarray(values)
    if v.size == 0:
        raise ValueError("kmeans_1d_lloyd needs at least one value")
    cnt, s1, s2, lo, _ = _histogram(v, bins)
    x = s1 / cnt
    n = x.shape[0]
    k = min(k, n)
    cdf = np.cumsum(cnt) / cnt.sum()
    centres = x[np.minimum(np.searchsorted(cdf, (np.arange(k) + 0.5) / k), n - 1)]
    centres = np.unique(centres)
    lab = np.zeros(n, dtype=np.intp)
    for _ in range(max(1, iters)):
        thr = 0.5 * (centres[1:] + centres[:-1])
        new = np.searchsorted(thr, x)
        w = np.bincount(new, weights=cnt, minlength=centres.shape[0])
        sm = np.bincount(new, weights=cnt * x, minlength=centres.shape[0])
        keep = w > 0
        centres = sm[keep] / w[keep]
        if np.array_equal(new, lab) and keep.all():
            break
        lab = new
    thr = 0.5 * (centres[1:] + centres[:-1])
    lab = np.searchsorted(thr, x)
    starts = [0, *[int(b) for b in np.flatnonzero(np.diff(lab)) + 1]]
    return _finish(cnt, s1, s2, lo, starts)
