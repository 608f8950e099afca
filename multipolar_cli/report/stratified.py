"""rliable's aggregate statistics (Agarwal et al., NeurIPS 2021), stratified by target instance.

- IQM, the interquartile mean: the mean of the middle 50 % of all runs' scores (25 % cut from each
  end, `scipy.stats.trim_mean(x, 0.25)`); less swayed by a few runs that failed or shone than the mean.
- Probability of improvement P(X > Y): per target instance, the chance that a run of X scores above
  a run of Y, ties counting 1/2 (the Mann-Whitney U statistic over nx * ny), then averaged over the
  targets both ran on. 0.5 is a draw.
- Stratified bootstrap: each resample draws, within every target (the stratum), as many runs as it has,
  with replacement; the CI is the percentile interval of the statistic over the resamples (rliable's
  default). It measures what another set of runs (seeds, source sets) on the same targets would give;
  with one run per target there is nothing to resample, and no CI.

`tests/test_report_stats.py` checks these against rliable itself.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np

BATCH = 1 << 20  # resampled values held at once (8 MB of float64): bounds memory for any number of runs


def iqm(scores: np.ndarray) -> np.ndarray:
    """Interquartile mean along the last axis."""
    n = scores.shape[-1]
    cut = int(0.25 * n)  # as trim_mean: floor(n / 4) scores off each end
    # partitioning at both cut points puts exactly the middle scores between them (no full sort)
    return np.partition(scores, (cut, n - cut - 1), axis=-1)[..., cut:n - cut].mean(axis=-1)


def improvement_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 over all pairs of a run of x and a run of y (the last axes)."""
    x, y = x[..., :, None], y[..., None, :]
    return np.mean(x > y, axis=(-2, -1)) + 0.5 * np.mean(x == y, axis=(-2, -1))


def _resample(runs: np.ndarray, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(n_resamples, len(runs)): each row len(runs) draws from `runs` with replacement."""
    return runs[rng.integers(0, len(runs), size=(n_resamples, len(runs)))]


def _batches(n_resamples: int, values_per_resample: int) -> Iterator[int]:
    size = max(1, BATCH // max(1, values_per_resample))
    for start in range(0, n_resamples, size):
        yield min(size, n_resamples - start)


def _percentile_ci(point: float, resampled: np.ndarray, confidence: float) -> tuple[float, float, float]:
    lo, hi = np.quantile(resampled, [(1 - confidence) / 2, (1 + confidence) / 2])
    return point, float(lo), float(hi)


def iqm_ci(strata: Sequence[Sequence[float]], n_resamples: int = 10_000, confidence: float = 0.95,
           seed: int = 0) -> tuple[float, float, float]:
    """(IQM, lo, hi) of the runs' scores given per target (`strata[s]`: the scores of target s's runs)."""
    strata = [np.asarray(s, dtype=np.float64) for s in strata if len(s)]
    if not strata:
        return math.nan, math.nan, math.nan
    point = float(iqm(np.concatenate(strata)))
    if all(len(s) < 2 for s in strata):
        return point, math.nan, math.nan
    rng = np.random.default_rng(seed)
    n = sum(len(s) for s in strata)
    resampled = np.concatenate([iqm(np.concatenate([_resample(s, b, rng) for s in strata], axis=1))
                                for b in _batches(n_resamples, n)])
    return _percentile_ci(point, resampled, confidence)


def poi_ci(x_strata: Sequence[Sequence[float]], y_strata: Sequence[Sequence[float]], n_resamples: int = 10_000,
           confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(P(X > Y), lo, hi): x_strata[s] and y_strata[s] are X's and Y's scores on the same target s;
    targets where either has no score are left out. X's and Y's runs are resampled independently."""
    pairs = [(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
             for x, y in zip(x_strata, y_strata, strict=True) if len(x) and len(y)]
    if not pairs:
        return math.nan, math.nan, math.nan
    point = float(np.mean([improvement_probability(x, y) for x, y in pairs]))
    if all(len(x) < 2 and len(y) < 2 for x, y in pairs):
        return point, math.nan, math.nan
    rng = np.random.default_rng(seed)
    work = max(len(x) * len(y) for x, y in pairs)  # the largest comparison matrix of one target
    resampled = np.concatenate([
        np.mean([improvement_probability(_resample(x, b, rng), _resample(y, b, rng)) for x, y in pairs], axis=0)
        for b in _batches(n_resamples, work)])
    return _percentile_ci(point, resampled, confidence)
