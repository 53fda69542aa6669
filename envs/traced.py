"""`traced_once(fn)`: fn traced once per input shapes, its dead code removed, then replayed.

Tracing MJX code is slow: a Python interpreter walks MuJoCo's pipeline op by op (cartpole's
Playground step is ~3 000 equations, ~2.5 s on a 2-core CPU), and every `jax.vmap` or program
that calls it walks it again. Much of it is dead: Playground's `reset` builds a whole `mjx.Data`
and runs `mjx.forward` on it, and the reset we take from it reads qpos and qvel alone (2 985
equations, 29 of them live). `traced_once` traces `fn` once per distinct input shapes into a
jaxpr, drops the equations no output depends on (JAX's own dead-code elimination, the pass XLA's
would make later anyway), and replays the rest (`eval_jaxpr`) wherever `fn` is called: under
`vmap`, `jit`, `jacfwd` or `scan` the replay is transformed as `fn` would be, from far fewer
equations and no Python of MuJoCo's.

The replay is the same operations in the same order as `fn`'s trace, so its results are bitwise
`fn`'s. `fn` must be pure and close over no tracer (true of an `Env`'s and a `Model`'s functions).
It uses three JAX internals (`dce_jaxpr`, `convert_constvars_jaxpr`, `eval_jaxpr`); where a JAX
release lacks them, `fn` is returned as is.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax

try:  # JAX internals: stable for years, but not public API
    from jax._src import core as _core
    from jax._src.interpreters import partial_eval as _pe

    _AVAILABLE = (
        hasattr(jax, "typeof")
        and all(hasattr(_pe, f) for f in ("dce_jaxpr", "convert_constvars_jaxpr"))
        and hasattr(_core, "eval_jaxpr")
    )
except ImportError:  # pragma: no cover - depends on the JAX release
    _AVAILABLE = False


def traced_once(fn: Callable) -> Callable:
    """`fn` (positional array/pytree arguments), traced once per argument structure and shapes."""
    if not _AVAILABLE:
        return fn
    programs: dict[Any, tuple[Any, list[Any], list[bool], Any] | None] = {}

    @functools.wraps(fn)
    def replay(*args):
        leaves, in_tree = jax.tree.flatten(args)
        avals = tuple(jax.typeof(x) for x in leaves)
        key = (in_tree, avals)
        if key not in programs:
            programs[key] = _trace(fn, in_tree, avals)
        if programs[key] is None:  # this JAX release's internals did not fit: fn as it is
            return fn(*args)
        jaxpr, consts, used, out_tree = programs[key]
        inputs = [x for x, keep in zip([*consts, *leaves], used, strict=True) if keep]
        return jax.tree.unflatten(out_tree, _core.eval_jaxpr(jaxpr, [], *inputs))

    return replay


def _trace(fn, in_tree, avals):
    """(jaxpr without dead code, its constants, which of constants + inputs it reads, output
    tree), or None where this JAX release's internals do not fit (then `fn` runs as it is)."""
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
    out_tree = []

    def flat(*leaves):
        out, tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, leaves)))
        out_tree.append(tree)
        return out

    closed = jax.make_jaxpr(flat)(*specs)  # fn's own errors (bad shapes) reach the caller
    try:
        jaxpr = _pe.convert_constvars_jaxpr(closed.jaxpr)  # constants become leading inputs
        live, used = _pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars), instantiate=True)
    except (AttributeError, TypeError, ValueError):  # the internals changed in this JAX release
        return None
    return live, list(closed.consts), list(used), out_tree[0]
