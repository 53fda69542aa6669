"""A categorical distributional critic (C51; Bellemare, Dabney and Munos 2017, arXiv 1707.06887).

The critic outputs logits over K atoms z_j = v_min + j·Δz, Δz = (v_max − v_min) / (K − 1), and
Q(s, a) = Σ_j softmax(logits)_j · z_j. Its target is the distribution of r + γ'·Z(s', a') — with
γ' = γ·discount, which also carries n-step returns' γ^(m−1) — projected back onto the support
(`project`, the paper's Algorithm 1), and the loss is the cross-entropy to it (`cross_entropy`).
DDPG's actor then maximises the critic's mean, as in D4PG (Barth-Maron et al. 2018) and FastTD3.

    z = support(101, -10.0, 10.0)                       # [K]
    q = expectation(logits, z)                          # [..., K] -> [...]
    target = project(next_probs, reward, gamma_discount, z)   # [B, K], rows sum to 1
    loss = jnp.mean(cross_entropy(logits, target))
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def support(num_atoms: int, v_min: float, v_max: float) -> jax.Array:
    """The K atoms z_j = v_min + j·(v_max − v_min)/(K − 1), float32 [K]."""
    if isinstance(num_atoms, bool) or not isinstance(num_atoms, int) or num_atoms < 2:
        raise ValueError(f"num_atoms={num_atoms!r} must be an int >= 2")
    if not v_min < v_max:
        raise ValueError(f"v_min={v_min} must be < v_max={v_max}")
    return jnp.linspace(v_min, v_max, num_atoms, dtype=jnp.float32)


def expectation(logits: jax.Array, z: jax.Array) -> jax.Array:
    """Q = Σ_j softmax(logits)_j · z_j.  logits: [..., K] -> [...]."""
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * z, axis=-1)


def project(probs: jax.Array, reward: jax.Array, gamma_discount: jax.Array, z: jax.Array) -> jax.Array:
    """Project the distribution of r + γ'·Z onto the support z (Bellemare et al. 2017, Alg. 1).

    Each atom's image T z_j = clip(r + γ'·z_j, v_min, v_max) sits at fractional index
    b_j = (T z_j − v_min)/Δz; its probability p_j is split between the neighbours l = ⌊b_j⌋ and
    u = ⌈b_j⌉ in proportion to closeness: m_l += p_j·(u − b_j), m_u += p_j·(b_j − l). Where b_j is
    an integer (l = u) the whole p_j goes to that atom (u is moved up, or l down at the top end).

    Args:
        probs: [B, K] the next state's distribution (rows sum to 1).
        reward: [B] (an n-step sum where the replay gives one).
        gamma_discount: [B] γ·discount: 0 where the episode terminated.
        z: [K] the support.
    Returns:
        [B, K] the projected target distribution, rows summing to 1 (to float32 rounding).
    """
    num_atoms = z.shape[0]
    v_min, v_max = z[0], z[-1]
    delta = (v_max - v_min) / (num_atoms - 1)
    tz = jnp.clip(reward[:, None] + gamma_discount[:, None] * z[None, :], v_min, v_max)
    b = jnp.clip((tz - v_min) / delta, 0.0, num_atoms - 1)
    lower = jnp.floor(b).astype(jnp.int32)
    upper = jnp.ceil(b).astype(jnp.int32)
    same = lower == upper
    # l = u: move one neighbour so that (u − b, b − l) = (1, 0) or (0, 1) carries the whole mass
    lower = jnp.where(same & (upper > 0), lower - 1, lower)
    upper = jnp.where(same & (lower == upper), upper + 1, upper)

    def one(p, lo, up, bj):
        m = jnp.zeros((num_atoms,), probs.dtype)
        return m.at[lo].add(p * (up - bj)).at[up].add(p * (bj - lo))

    return jax.vmap(one)(probs, lower, upper, b)


def cross_entropy(logits: jax.Array, target: jax.Array) -> jax.Array:
    """−Σ_j target_j · log softmax(logits)_j.  [..., K], [..., K] -> [...]."""
    return -jnp.sum(target * jax.nn.log_softmax(logits, axis=-1), axis=-1)
