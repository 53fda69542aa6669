"""Statistics over seeds: the interquartile mean and stratified percentile bootstrap intervals.

* mean, median and IQM (interquartile mean, Agarwal et al. 2021, "Deep RL at the Edge of the
  Statistical Precipice"): the mean of the middle 50% of the sorted sample, where each of the n
  values holds probability mass 1/n and a value straddling the 25% or 75% quantile counts with the
  fraction of its mass that lies inside [0.25, 0.75]. For n divisible by 4 this is the plain 25%
  trimmed mean; otherwise the boundary values get fractional weights (see `iqm_weights`).
* 95% confidence intervals from a stratified percentile bootstrap: seeds are resampled with
  replacement within each task (stratum), the statistic is recomputed on each of `n_boot` resamples,
  and the 2.5 / 97.5 percentiles of those are the interval. The generator is a seeded
  `numpy.random.Generator` (one stream per config, derived from the report seed and the config's
  label), so the same directory always gives the same report. With one seed the interval degenerates
  to the value itself and the report says n=1.

Everything here is plain numpy; rliable is not used because it requires pandas<3.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Statistic = Callable[..., Any]


def iqm_weights(n: int) -> np.ndarray:
    """Weights of the n sorted values in the interquartile mean (they sum to 1).

    Value i (1-based, ascending) holds the quantile interval [(i-1)/n, i/n]; its weight is twice the
    length of that interval's overlap with [0.25, 0.75]. E.g. n=4: (0, ½, ½, 0); n=5: (0, .3, .4, .3, 0).
    """
    if n < 1:
        raise ValueError("the interquartile mean of an empty sample is undefined")
    edges = np.arange(n + 1, dtype=np.float64) / n
    return 2.0 * (np.clip(edges[1:], 0.25, 0.75) - np.clip(edges[:-1], 0.25, 0.75))


def iqm(x: Any, axis: int = -1) -> Any:
    """Interquartile mean along `axis`, with fractional weights at the quartiles (see `iqm_weights`)."""
    x = np.sort(np.asarray(x, dtype=np.float64), axis=axis)
    return np.moveaxis(x, axis, -1) @ iqm_weights(x.shape[axis])


def _mean(x: Any, axis: int = -1) -> Any:
    return np.mean(np.asarray(x, dtype=np.float64), axis=axis)


def _median(x: Any, axis: int = -1) -> Any:
    return np.median(np.asarray(x, dtype=np.float64), axis=axis)


STATISTICS: dict[str, Statistic] = {"mean": _mean, "median": _median, "iqm": iqm}


def _statistic(statistic: str | Statistic) -> Statistic:
    if callable(statistic):
        return statistic
    try:
        return STATISTICS[statistic]
    except KeyError:
        raise ValueError(f"unknown statistic {statistic!r}; choose one of {', '.join(STATISTICS)}") from None


def _generator(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def stratified_bootstrap(
    strata: Sequence[Any],
    statistic: str | Statistic = "iqm",
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> tuple[Any, Any, Any]:
    """Point estimate and percentile bootstrap interval `(point, lo, hi)` of `statistic`.

    `strata` holds one array per task, shaped `[n_k, ...]` (seeds first; trailing axes such as
    evaluation steps are carried along, so a whole learning curve is done at once). Each resample
    draws n_k seeds with replacement from every stratum separately, concatenates the strata, and
    applies `statistic(x, axis=0)` over the seed axis; the point estimate is the statistic of the
    original concatenated sample. If every stratum holds a single seed, every resample equals the
    sample, so the interval is the point itself (returned without resampling).
    """
    fn = _statistic(statistic)
    strata = [np.asarray(s, dtype=np.float64) for s in strata]
    if not strata or any(len(s) == 0 for s in strata):
        raise ValueError("every stratum needs at least one value")
    point = fn(np.concatenate(strata, axis=0), axis=0)
    if n_boot <= 0 or all(len(s) == 1 for s in strata):
        return point, point, point
    rng = _generator(seed)
    draws = [s[rng.integers(0, len(s), size=(n_boot, len(s)))] for s in strata]  # [B, n_k, ...]
    boot = fn(np.concatenate(draws, axis=1), axis=1)  # [B, ...]
    tail = 50.0 * (1.0 - confidence)
    lo, hi = np.percentile(boot, [tail, 100.0 - tail], axis=0)
    return point, lo, hi


def bootstrap_ci(
    x: Any,
    statistic: str | Statistic = "iqm",
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> tuple[Any, Any, Any]:
    """`stratified_bootstrap` with a single stratum (one task): resample the seeds of `x`."""
    return stratified_bootstrap([x], statistic, n_boot=n_boot, confidence=confidence, seed=seed)
