"""What a task's readers — its observation, reward and termination — read of `mjx.Data`.

`observed_by_early_stages` decides, from the readers' jaxprs, whether an env step may observe the
state it reached with MJX's position and velocity stages alone (`Physics.advance`'s
`observe_after`) instead of a full `mjx.forward` with its constraint solver: a task that reads a
touch sensor, a force or an acceleration keeps the full forward.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from jax.extend.core import Literal


def observed_by_early_stages(
    data: Any, late: frozenset[int], x: Any, u: Any, observe: Callable, reward: Callable, terminated: Callable
) -> bool:
    """Whether `observe(data)` and `reward(data, u)` read none of the `late` leaves of `mjx.Data`
    (those `mjx.forward` writes after its velocity stage; indices in `jax.tree.flatten`'s order), and
    `terminated(x, data)` reads no leaf at all: then `Physics.advance` may observe x' with the
    position and velocity stages alone (`observe_after`). Decided from the functions' jaxprs (which
    inputs their outputs depend on), so a task that reads a touch sensor, a force or an acceleration
    keeps the full forward. `data`, `x` [n] and `u` [nu] are abstract (`jax.ShapeDtypeStruct`s)."""
    return not (
        _reads(observe, data) & late
        or _reads(reward, data, u) & late
        or _reads(lambda d, x: terminated(x, d), data, x)
    )


def _reads(fn: Callable, data: Any, *args: Any) -> set[int]:
    """The leaves of `data` (in `jax.tree.flatten`'s order) that `fn(data, *args)`'s outputs depend
    on: a backward liveness pass over its jaxpr, where an equation with a nested jaxpr (a loop, a
    `jit`) counts as reading all its inputs."""
    leaves, tree = jax.tree.flatten(data)
    jaxpr = jax.make_jaxpr(lambda ls, *a: fn(jax.tree.unflatten(tree, ls), *a))(leaves, *args).jaxpr
    live = {v for v in jaxpr.outvars if not isinstance(v, Literal)}
    for eqn in reversed(jaxpr.eqns):
        if any(v in live for v in eqn.outvars):
            live.update(v for v in eqn.invars if not isinstance(v, Literal))
    return {i for i, v in enumerate(jaxpr.invars[: len(leaves)]) if v in live}
