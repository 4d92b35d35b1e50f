"""The statistics a study reports: exact binomial intervals, rank correlations, Sobol' indices."""

from __future__ import annotations

import numpy as np


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for a probability seen ``k`` times in ``n`` trials.

    ``k = 0`` gives ``(0, 1 - (alpha/2)^(1/n))``: with no failure seen the
    probability is only bounded above.
    """
    from scipy.stats import beta

    if n <= 0:
        return float("nan"), float("nan")
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


#: Fewer finite rows than this give no rank correlation (a handful of points gives +-1 by chance).
MIN_ROWS = 10


def spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman rank correlation of each column of ``x`` (n, p) with ``y`` (n,), over rows where ``y`` is finite.

    Ties get average ranks (Pearson correlation of the ranks); a constant
    column, or fewer than :data:`MIN_ROWS` finite rows, gives NaN.
    """
    from scipy.stats import rankdata

    ok = np.isfinite(y) & np.all(np.isfinite(x), axis=1)
    if ok.sum() < MIN_ROWS:
        return np.full(x.shape[1], np.nan)
    rx = rankdata(x[ok], axis=0)
    ry = rankdata(y[ok])
    rx = rx - rx.mean(axis=0)
    ry = ry - ry.mean()
    den = np.sqrt((rx * rx).sum(axis=0) * (ry * ry).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (rx * ry[:, None]).sum(axis=0) / np.where(den > 0, den, 1.0), np.nan)


def sobol_indices(f: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """First-order (Saltelli 2010) and total (Jansen 1999) indices from a Saltelli design's outputs.

    ``f`` (n_base * (d + 2),) in run order: for each base point A, B, then A
    with column k from B (k = 0..d-1).  Base points with a non-finite output
    are dropped.  Returns ``(S1 (d,), ST (d,))``::

        V   = var([f_A, f_B])
        S1k = mean(f_B (f_ABk - f_A)) / V
        STk = mean((f_A - f_ABk)^2) / (2 V)
    """
    g = np.asarray(f, np.float64).reshape(-1, d + 2)
    g = g[np.all(np.isfinite(g), axis=1)]
    if len(g) < 2:
        return np.full(d, np.nan), np.full(d, np.nan)
    fa, fb, fab = g[:, 0], g[:, 1], g[:, 2:]
    v = np.var(np.concatenate([fa, fb]))
    if v <= 0:
        return np.full(d, np.nan), np.full(d, np.nan)
    s1 = np.mean(fb[:, None] * (fab - fa[:, None]), axis=0) / v
    st = np.mean((fa[:, None] - fab) ** 2, axis=0) / (2 * v)
    return s1, st
