"""Statistics as the paper's §V: a permutation test for the difference in success rate between two stacks.

Two-sided by default; one-sided ("greater": a's mean above b's) where a claim has a direction, e.g. memory
beats the current-only latent. Many pairs make many tests, so `holm` adjusts a family's p-values (Holm 1979:
step-down Bonferroni, which controls the family-wise error rate under any dependence between the tests).

The test statistic is mean(a) - mean(b) over the per-trial outcomes (1 = success); under the null hypothesis
the stack labels are exchangeable, so the p-value is the share of label permutations whose |difference| is at
least the observed one. With n_permutations random permutations the estimate counts the observed labelling
as one of them, p = (1 + #{|d_perm| >= |d_obs|}) / (1 + n_permutations) (Phipson & Smyth 2010), so it is never
0; `exact_permutation_p` enumerates every relabelling for small samples (the test's reference value).
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def _check(a, b) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
    if len(x) == 0 or len(y) == 0:
        raise ValueError(f"permutation test: both samples need at least one value (got {len(x)} and {len(y)})")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("permutation test: samples must be finite")
    return x, y


ALTERNATIVES = ("two-sided", "greater", "less")


def permutation_test(a, b, n_permutations: int = 10_000, seed: int = 0, alternative: str = "two-sided"
                     ) -> tuple[float, float]:
    """(observed mean(a) - mean(b), p-value) from n_permutations random relabellings (seeded); alternative
    "greater" tests mean(a) > mean(b), "less" mean(a) < mean(b)."""
    x, y = _check(a, b)
    if n_permutations < 1:
        raise ValueError(f"permutation test: n_permutations = {n_permutations}; expected >= 1")
    if alternative not in ALTERNATIVES:
        raise ValueError(f"permutation test: alternative {alternative!r}; expected one of {ALTERNATIVES}")
    pooled = np.concatenate([x, y])
    n, na = len(pooled), len(x)
    observed = float(x.mean() - y.mean())
    rng = np.random.default_rng(seed)
    # One argsort of a random matrix = n_permutations independent permutations, in chunks to bound memory.
    extreme = 0
    total = pooled.sum()
    tol = 1e-12 * max(1.0, abs(observed))
    for start in range(0, n_permutations, 2000):
        k = min(2000, n_permutations - start)
        idx = np.argsort(rng.random((k, n)), axis=1)[:, :na]
        sa = pooled[idx].sum(axis=1)
        d = sa / na - (total - sa) / (n - na)
        if alternative == "greater":
            extreme += int(np.count_nonzero(d >= observed - tol))
        elif alternative == "less":
            extreme += int(np.count_nonzero(d <= observed + tol))
        else:
            extreme += int(np.count_nonzero(np.abs(d) >= abs(observed) - tol))
    return observed, (1.0 + extreme) / (1.0 + n_permutations)


def holm(pvalues: list[float]) -> list[float]:
    """Holm-adjusted p-values, in the input's order: the k-th smallest of m becomes max over j <= k of
    min(1, (m - j + 1) p_(j))."""
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1 or not np.all((p >= 0.0) & (p <= 1.0)):
        raise ValueError(f"holm: p-values must be a list of numbers in [0, 1], got {pvalues!r}")
    m = len(p)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return [float(v) for v in out]


def exact_permutation_p(a, b) -> float:
    """The exact two-sided p-value over all C(n, len(a)) relabellings (small samples only: n <= 20)."""
    x, y = _check(a, b)
    pooled = np.concatenate([x, y])
    n, na = len(pooled), len(x)
    if n > 20:
        raise ValueError(f"exact_permutation_p: {n} values means {math.comb(n, na)} relabellings; use permutation_test")
    observed = abs(x.mean() - y.mean())
    total = pooled.sum()
    count = hits = 0
    for combo in itertools.combinations(range(n), na):
        sa = pooled[list(combo)].sum()
        count += 1
        hits += abs(sa / na - (total - sa) / (n - na)) >= observed - 1e-12 * max(1.0, observed)
    return hits / count
