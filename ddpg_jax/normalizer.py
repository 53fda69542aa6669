"""Running mean and variance of observations, for normalising the networks' inputs (issue #20).

The statistics are a pytree of arrays, so they live in the training carry, vmap over a sweep's runs
and checkpoint with the agent:

    stats = init(obs_dim)
    stats = update(stats, obs)        # obs [N, O], a batch of collected observations
    x = normalize(stats, obs)         # (obs − mean) / √(var + ε), clipped to ±clip

`update` combines the batch's moments with the running ones exactly (Chan, Golub and LeVeque 1979,
the parallel form of Welford's algorithm), so after any sequence of batches `mean` and `var` are the
mean and the population variance (ddof 0) of every observation seen, as numpy computes them over
their concatenation (up to float32 rounding).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

EPS = 1e-8
"""ε under the square root: a dimension that never varied (var 0) normalises to 0, not to inf."""
CLIP = 10.0
"""Normalised observations are clipped to ±CLIP (as SB3's VecNormalize does)."""


class RunningStats(NamedTuple):
    """Moments of every observation seen."""

    mean: jax.Array  # [O]
    var: jax.Array  # [O] population variance (ddof 0)
    count: jax.Array  # [] float32, observations seen (exact to 2^24; beyond, the weights n_b/n
    # round at relative 1e-7, which does not matter for a normaliser)


def init(obs_dim: int) -> RunningStats:
    """No observation seen: mean 0, var 1, count 0 (`normalize` only clips until `update`)."""
    if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim <= 0:
        raise ValueError(f"obs_dim={obs_dim!r} must be a positive int")
    f32 = jnp.float32
    return RunningStats(jnp.zeros((obs_dim,), f32), jnp.ones((obs_dim,), f32), jnp.zeros((), f32))


def update(stats: RunningStats, obs: jax.Array) -> RunningStats:
    """Fold a batch obs [N, O] into `stats`:

        n = n_a + n_b,  δ = mean_b − mean_a,  mean = mean_a + δ·n_b / n,
        var = (n_a·var_a + n_b·var_b + δ²·n_a·n_b / n) / n.

    With n_a = 0 the result is the batch's own mean and variance (the initial var 1 has weight 0).
    """
    obs = jnp.asarray(obs, jnp.float32).reshape(-1, stats.mean.shape[-1])
    n_b = jnp.asarray(obs.shape[0], jnp.float32)
    mean_b = jnp.mean(obs, axis=0)
    var_b = jnp.mean(jnp.square(obs - mean_b), axis=0)
    n = stats.count + n_b
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b / n)
    m2 = stats.var * stats.count + var_b * n_b + jnp.square(delta) * (stats.count * n_b / n)
    return RunningStats(mean=mean, var=m2 / n, count=n)


def normalize(stats: RunningStats, obs: jax.Array, clip: float = CLIP) -> jax.Array:
    """clip((obs − mean) / √(var + ε), −clip, clip).  obs: [..., O] -> [..., O]."""
    return jnp.clip((obs - stats.mean) / jnp.sqrt(stats.var + EPS), -clip, clip)
