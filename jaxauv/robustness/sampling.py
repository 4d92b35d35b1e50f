"""Sample designs: each run's design point and noise index from its global index alone.

A run's inputs never depend on how the study is cut into chunks or where a
chunk runs, so any chunking, worker count or engine gives the same samples.

* ``sobol``: scrambled Sobol' points (``scipy.stats.qmc.Sobol``, seeded); run
  ``i`` is point ``i`` of the sequence (``fast_forward``).
* ``lhs``: a Latin hypercube of the study's size (``qmc.LatinHypercube``,
  seeded); run ``i`` is its row ``i`` (the design depends on the total count,
  which the manifest fixes).
* ``random``: independent uniforms from a NumPy generator seeded by
  ``(seed, i)``.

With ``sobol_indices`` the base design has ``2 D`` columns, matrices A and B
(Saltelli's scheme), and base point ``j`` gives ``D + 2`` runs: A_j, B_j and
A_j with column k taken from B_j (k = 0..D-1).  A_j and the mixed rows share
A_j's noise; B_j has its own.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np

from .spread import Spread

ROLE_A, ROLE_B = 0, 1  # role of a run; 2 + k is A with column k from B


def runs_per_base(spread: Spread) -> int:
    return spread.design_dims + 2 if spread.sobol_indices else 1


def total_runs(spread: Spread, n_base: int) -> int:
    return n_base * runs_per_base(spread)


@functools.lru_cache(maxsize=4)
def _lhs(d: int, seed: int, n: int) -> np.ndarray:
    from scipy.stats import qmc

    return qmc.LatinHypercube(d=d, seed=seed).random(n)


def base_points(method: str, d: int, seed: int, n_base: int, start: int, stop: int) -> np.ndarray:
    """Rows ``start..stop-1`` of the base design, (stop - start, d) in [0, 1)."""
    from scipy.stats import qmc

    if not 0 <= start <= stop <= n_base:
        raise ValueError(f"design rows {start}..{stop} outside 0..{n_base}")
    if method == "sobol":
        eng = qmc.Sobol(d=d, scramble=True, seed=seed)
        if start:
            eng.fast_forward(start)
        with warnings.catch_warnings():  # balance is a property of the whole 2^m set, not of a chunk
            warnings.simplefilter("ignore", UserWarning)
            return eng.random(stop - start)
    if method == "lhs":
        return _lhs(d, seed, n_base)[start:stop]
    if method == "random":
        return np.stack([np.random.default_rng([seed, j]).random(d) for j in range(start, stop)]) \
            if stop > start else np.zeros((0, d))
    raise ValueError(f"unknown design method {method!r}")


def design(spread: Spread, n_base: int, start: int, stop: int):
    """Runs ``start..stop-1`` of the study: ``(u (n, D), role (n,), base (n,), noise (n,))``.

    ``u`` are design points in [0, 1), ``role`` as above, ``base`` the base
    point index and ``noise`` the index the run's PRNG key is folded from.
    """
    d = spread.design_dims
    idx = np.arange(start, stop)
    if not spread.sobol_indices:
        u = base_points(spread.method, d, spread.seed, n_base, start, stop)
        return u, np.zeros(len(idx), np.int64), idx, idx
    per = d + 2
    base = idx // per
    role = idx % per
    j0, j1 = (int(base[0]), int(base[-1]) + 1) if len(idx) else (0, 0)
    m = base_points(spread.method, 2 * d, spread.seed, n_base, j0, j1)[base - j0]
    a, b = m[:, :d], m[:, d:]
    u = a.copy()
    u[role == ROLE_B] = b[role == ROLE_B]
    mixed = role >= 2
    cols = role[mixed] - 2
    u[np.flatnonzero(mixed), cols] = b[np.flatnonzero(mixed), cols]
    noise = 2 * base + (role == ROLE_B)
    return u, role, base, noise
