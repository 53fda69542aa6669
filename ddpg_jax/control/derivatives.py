"""Rollouts and derivatives along a trajectory, the first step of each iLQR iteration (`ilqr`).

Conventions (shapes for one problem; batch with `jax.vmap`):

    n: state dim, m: control dim, T: horizon (number of controls)
    dynamics(x [n], u [m], t []) -> x' [n]                    t: traced int32 in [0, T)
    cost(x [n], u [m], t []) -> []                            t == T: terminal cost, u is zeros

`t` is a traced int32 scalar: branch on it with `jnp.where` / `lax.cond`, never with Python `if`.

Derivatives (all forward mode, so they work through MJX physics whose solver iterates; reverse mode
does not, see shared/FACTS.md): `f_x = ∂f/∂x`, `f_u = ∂f/∂u` by `vmap(jacfwd)` over time; cost
gradients and exact Hessians by forward-over-forward `jacfwd(jacfwd)`. Second derivatives of the
dynamics are dropped (iLQR, not full DDP).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

Dynamics = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
Cost = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class Derivatives(NamedTuple):
    """Linearised dynamics and quadratised cost along a trajectory (lower-case l is the cost)."""

    fx: jax.Array  # [T, n, n]   ∂f/∂x
    fu: jax.Array  # [T, n, m]   ∂f/∂u
    lx: jax.Array  # [T+1, n]    ∂l/∂x (index T: terminal cost)
    lu: jax.Array  # [T, m]
    lxx: jax.Array  # [T+1, n, n]
    lux: jax.Array  # [T, m, n]  ∂²l/∂u∂x
    luu: jax.Array  # [T, m, m]


def times(T: int) -> jax.Array:
    return jnp.arange(T, dtype=jnp.int32)


def forward(dynamics, cost, x0, X, U, K, k, alpha, lower, upper):
    """Closed-loop rollout û_t = clip(U_t + α k_t + K_t (x̂_t − X_t)); returns (X̂ [T+1,n], Û [T,m], Ĵ [])."""
    T, m = U.shape
    dtype = x0.dtype

    def step(x, inp):
        Xt, Ut, Kt, kt, lo, hi, t = inp
        u = jnp.clip(Ut + alpha * kt + Kt @ (x - Xt), lo, hi)
        c = jnp.asarray(cost(x, u, t), dtype)
        return jnp.asarray(dynamics(x, u, t), dtype), (x, u, c)

    xT, (Xs, Us, cs) = lax.scan(step, x0, (X[:-1], U, K, k, lower, upper, times(T)))
    J = jnp.sum(cs) + jnp.asarray(cost(xT, jnp.zeros((m,), dtype), jnp.int32(T)), dtype)
    return jnp.concatenate([Xs, xT[None]]), Us, J


@partial(jax.jit, static_argnums=(0, 1))
def rollout(dynamics: Dynamics, cost: Cost, x0: jax.Array, U: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Open-loop rollout of U [T, m] from x0 [n]: returns (X [T+1, n], total cost [])."""
    x0 = jnp.asarray(x0)
    U = jnp.asarray(U, x0.dtype)
    T, m = U.shape
    n = x0.shape[0]
    zeros = jnp.zeros((T + 1, n), x0.dtype)
    inf = jnp.full((T, m), jnp.inf, x0.dtype)
    X, _, J = forward(
        dynamics, cost, x0, zeros, U, jnp.zeros((T, m, n), x0.dtype), jnp.zeros_like(U), 0.0, -inf, inf
    )
    return X, J


@partial(jax.jit, static_argnums=(0, 1))
def linearize(dynamics: Dynamics, cost: Cost, X: jax.Array, U: jax.Array) -> Derivatives:
    """Dynamics Jacobians and cost gradients/Hessians along (X [T+1, n], U [T, m]), forward mode only."""
    T, m = U.shape
    dtype = X.dtype
    fx, fu = jax.vmap(jax.jacfwd(dynamics, argnums=(0, 1)))(X[:-1], U, times(T))

    def quadratize(x, u, t):
        grad = jax.jacfwd(cost, argnums=(0, 1))

        def grad_twice(x, u):
            g = grad(x, u, t)
            return g, g

        ((lxx, _), (lux, luu)), (lx, lu) = jax.jacfwd(grad_twice, argnums=(0, 1), has_aux=True)(x, u)
        return lx, lu, lxx, lux, luu

    lx, lu, lxx, lux, luu = jax.vmap(quadratize)(X[:-1], U, times(T))
    terminal = lambda x: cost(x, jnp.zeros((m,), dtype), jnp.int32(T))
    lxT = jax.jacfwd(terminal)(X[-1])
    lxxT = jax.jacfwd(jax.jacfwd(terminal))(X[-1])
    cast = lambda a: jnp.asarray(a, dtype)
    return Derivatives(
        fx=cast(fx),
        fu=cast(fu),
        lx=cast(jnp.concatenate([lx, lxT[None]])),
        lu=cast(lu),
        lxx=cast(jnp.concatenate([lxx, lxxT[None]])),
        lux=cast(lux),
        luu=cast(luu),
    )
