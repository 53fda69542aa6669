"""`lax.cond` that stays a branch when the loop is vmapped over runs.

Vmapped over runs (seeds, a sweep's points), a `lax.cond` whose predicate differs per run is run as
a select that evaluates both branches on every call: model-based NAF's refit (a TVLG fit or the NN
statistics over D, iLQG) would then run on every iteration instead of once per episode, and
imagination and its updates would go on costing after `imagination_episodes`. When the host vmaps
with `axis_name=train.RUN_AXIS` ("runs"), `cond` ORs the predicate over that axis, which makes it
unbatched. Each run still takes its own branch, and the runs' episodes end together, so the values
are those of plain `lax.cond` up to float rounding (XLA compiles a branch differently from the
inline select: on CPU the two programs agree to ~1e-6 and then drift apart as any two compiles do).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from ddpg_jax.train import RUN_AXIS


def where(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """`jnp.where(pred, a, b)` leaf by leaf over two pytrees of one structure."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def cond(pred: jax.Array, true_fn: Callable, false_fn: Callable, *operands: Any) -> Any:
    """`lax.cond(pred, true_fn, false_fn, *operands)` that, vmapped over runs with
    `axis_name=RUN_AXIS`, evaluates `true_fn` only on calls where some run's `pred` holds (see
    `any_run`), and then still takes each run's own branch: the values of `lax.cond`."""

    def either(*ops):
        return where(pred, true_fn(*ops), false_fn(*ops))

    return jax.lax.cond(any_run(pred), either, false_fn, *operands)


def any_run(pred: jax.Array) -> jax.Array:
    """`pred` OR-ed over the run axis when the caller vmaps with `axis_name=RUN_AXIS`, else `pred`.

    The max over the named run axis is unbatched, so the branch runs only on iterations where some
    run needs it. The runs of one program share T, E and the warmup and never terminate, so their
    episodes end together (and their imagination and model-training switches flip together).
    """
    try:
        return jax.lax.pmax(pred.astype(jnp.int32), RUN_AXIS) > 0
    except NameError:  # not under a vmap that names the run axis
        return pred
