"""NAF: normalized advantage functions (Gu, Lillicrap, Sutskever, Levine 2016, arXiv 1603.00748).

Continuous Q-learning with a Q function whose maximiser is known in closed form (§4):

    Q(x, u) = A(x, u) + V(x),    A(x, u) = −½ (u − μ(x))ᵀ P(x) (u − μ(x)),    P(x) = L(x) L(x)ᵀ,

with L(x) lower-triangular, its entries the outputs of a linear layer and its diagonal exponentiated,
so P is positive definite and argmax_u Q(x, u) = μ(x), max_u Q(x, u) = V(x). There is no actor: the
target is y = r + γ·d·V'(x') from a soft-updated target network (Alg. 1).

The agent plugs into the trainer like `ddpg`, as the value `AGENT` (`types.Agent`):

    state = init(key, spec, NAFConfig(...), hp)  # or the trainer's Config, read by NAFConfig.of
    action = policy(state, obs)                  # μ(x), deterministic, in [-1, 1]
    action = explore(state, obs, eps)            # clip(μ(x) + ε, −1, 1), ε optionally precision-shaped
    v = value(state, obs)                        # V(x)
    state, metrics = update(state, batch, hp)    # one gradient step on the TD loss

Three separate MLP towers (`networks.MLP`; the paper's "two hidden layers of 200 ReLU units" for
each of V, μ and L; widths `NAFConfig.hidden`, from the trainer's `actor_hidden`) with the DDPG
initialisation of `networks.Dense`: at init the final layers are U[-3e-3, 3e-3], so V ≈ 0, μ ≈ 0 and L ≈ I.

Numerics: exp of the raw diagonal overflows float32 above ≈ 88, and the loss (which is quartic in
the diagonal of L) long before. The log-diagonal is therefore bounded smoothly,
    log L_ii = b·tanh(raw_ii / b),   b = `LOG_DIAG_BOUND` = 5,
which is the identity to first order near 0 and keeps L_ii ∈ [e^-5, e^5] ≈ [6.7e-3, 148].
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.linalg import solve_triangular

from ddpg_jax import optim
from ddpg_jax.config import HParams
from ddpg_jax.networks import MLP, Actor, apply_train
from ddpg_jax.optim import l2_penalty, soft_update
from ddpg_jax.types import Agent, Metrics, Transition

Variables = Any  # flax variable dict: {"params": ..., "batch_stats": ...}

LOG_DIAG_BOUND = 5.0
"""|log L_ii| ≤ this (smoothly): L_ii ∈ [e^-5, e^5], first-row curvature P_11 ≤ e^10 ≈ 2.2e4."""


# Pure algebra ---------------------------------------------------------------------------------------


def num_tril(act_dim: int) -> int:
    """A(A+1)/2: the number of free entries of an A×A lower-triangular matrix."""
    return act_dim * (act_dim + 1) // 2


def bounded_log_diag(raw: jax.Array, bound: float = LOG_DIAG_BOUND) -> jax.Array:
    """b·tanh(raw / b): ≈ raw for |raw| ≪ b, never beyond ±b, finite gradient everywhere."""
    return bound * jnp.tanh(raw / bound)


def tril(raw: jax.Array, act_dim: int, *, bound: float = LOG_DIAG_BOUND) -> jax.Array:
    """Lower-triangular L with a positive (exponentiated, bounded) diagonal.

    The entries of `raw` fill the lower triangle row by row, in `numpy.tril_indices(act_dim)` order:
    for A = 2, raw = [r0, r1, r2] gives L = [[exp(g(r0)), 0], [r1, exp(g(r2))]], g = `bounded_log_diag`.

    Args:
      raw: [..., A(A+1)/2] linear outputs.
      act_dim: A (static).
      bound: b of the bounded log-diagonal (static).
    Returns:
      L: [..., A, A]; P = L Lᵀ is positive definite.
    """
    n = num_tril(act_dim)
    if raw.shape[-1] != n:
        raise ValueError(f"raw has {raw.shape[-1]} entries in its last axis; act_dim={act_dim} needs {n}")
    rows, cols = np.tril_indices(act_dim)
    # Gather the strictly lower entries into place; index n points at an appended zero.
    index = np.full((act_dim, act_dim), n)
    strict = rows > cols
    index[rows[strict], cols[strict]] = np.flatnonzero(strict)
    padded = jnp.concatenate([raw, jnp.zeros_like(raw[..., :1])], axis=-1)
    lower = jnp.take(padded, index, axis=-1)  # [..., A, A], zero on and above the diagonal
    diag = jnp.exp(bounded_log_diag(jnp.take(raw, np.flatnonzero(~strict), axis=-1), bound))  # [..., A]
    return lower + diag[..., :, None] * jnp.eye(act_dim, dtype=raw.dtype)


def advantage(mu: jax.Array, L: jax.Array, u: jax.Array) -> jax.Array:
    """A(x, u) = −½ (u − μ)ᵀ L Lᵀ (u − μ) = −½ ‖Lᵀ(u − μ)‖²  (Gu et al. 2016, §4).

    Args:
      mu: [..., A] maximising action μ(x).
      L: [..., A, A] lower-triangular factor of P(x).
      u: [..., A] action.
    Returns:
      A: [...], ≤ 0 and = 0 at u = μ.
    """
    z = jnp.einsum("...ji,...j->...i", L, u - mu)  # Lᵀ (u − μ)
    return -0.5 * jnp.sum(jnp.square(z), axis=-1)


def precision_noise(L: jax.Array, eps: jax.Array) -> jax.Array:
    """L⁻ᵀ ε by a triangular solve: for ε ~ N(0, c·I) it is N(0, c·P⁻¹), P = L Lᵀ.

    Cov(L⁻ᵀ ε) = L⁻ᵀ (c·I) L⁻¹ = c·(L Lᵀ)⁻¹ = c·P⁻¹: exploration is wide along directions where Q is
    flat and narrow where it is sharply peaked (Gu et al. 2016: exploration noise ∝ P(x)⁻¹).

    Args:
      L: [..., A, A] lower-triangular with nonzero diagonal.
      eps: [..., A] innovations.
    Returns:
      [..., A].
    """
    return solve_triangular(L, eps[..., None], trans="T", lower=True)[..., 0]


# Networks -------------------------------------------------------------------------------------------


class NAFNetwork(nn.Module):
    """The three NAF heads as separate towers.  obs: [..., O] ->
    (V [...], μ [..., A] in [-1, 1] (tanh), raw [..., A(A+1)/2] for `tril`)."""

    act_dim: int
    hidden: tuple[int, ...] = (200, 200)
    norm: str = "batch"

    @nn.compact
    def __call__(self, obs: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array, jax.Array]:
        v = MLP(1, self.hidden, self.norm, name="value")(obs, train)[..., 0]
        mu = jnp.tanh(MLP(self.act_dim, self.hidden, self.norm, name="mu")(obs, train))
        raw = MLP(num_tril(self.act_dim), self.hidden, self.norm, name="l")(obs, train)
        return v, mu, raw


# Agent state ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NAFConfig:
    """What the agent reads of the configuration: static, hashable (changing it recompiles)."""

    hidden: tuple[int, ...] = (200, 200)
    """Hidden widths of each of the three towers."""
    norm: str = "batch"
    """batch, layer or none (`networks`)."""
    target_network: bool = True
    """False: the online network stands in for the target (the ablation)."""
    precision_noise_from: int = -1
    """Gradient-update count (`AgentState.step`) from which `explore` shapes ε by L⁻ᵀ; -1: never."""

    @classmethod
    def of(cls, cfg: Any) -> NAFConfig:
        """The fields of a trainer `config.Config` it needs (`actor_hidden` sizes the towers;
        `naf_precision_noise_after`, in env steps, becomes an update count: `precision_noise_start`)."""
        return cls(
            hidden=tuple(cfg.actor_hidden),
            norm=cfg.norm,
            target_network=cfg.target_network,
            precision_noise_from=precision_noise_start(cfg),
        )


@dataclasses.dataclass(frozen=True)
class NAFStatic:
    """Static structure of the agent (hashable, part of the pytree definition)."""

    obs_dim: int
    act_dim: int
    config: NAFConfig

    @property
    def network(self) -> NAFNetwork:
        return NAFNetwork(self.act_dim, self.config.hidden, self.config.norm)


@flax.struct.dataclass
class AgentState:
    """Everything the agent learns. Every field but `static` is an array pytree."""

    net: Variables  # {"params", ["batch_stats"]}: towers "value", "mu", "l"
    target: Variables  # soft-updated copy of `net`
    opt: optax.OptState
    step: jax.Array  # [] int32, gradient updates taken
    static: NAFStatic = flax.struct.field(pytree_node=False)


def precision_noise_start(cfg: Any) -> int:
    """Translate `cfg.naf_precision_noise_after` (env steps; < 0 off) to a gradient-update count.

    In the trainer's loop the action of learning iteration i (0-based, after `warmup_iterations`)
    is chosen when `state.step == i·updates_per_step` and covers env steps from
    (warmup_iterations + i)·num_envs on; so "from env step N" is "from update
    max(0, ⌈N / num_envs⌉ − warmup_iterations)·updates_per_step". With `make_train(updates=False)`
    the count never advances and the switch fires only if it is 0.
    """
    after = cfg.naf_precision_noise_after
    if after < 0:
        return -1
    return max(0, math.ceil(after / cfg.num_envs) - cfg.warmup_iterations) * cfg.updates_per_step


def init(key: jax.Array, spec: Any, config: NAFConfig | Any, hp: HParams) -> AgentState:
    """Initialise the three towers, their target copy and the Adam state (lr = `hp.critic_lr`).

    Args:
      key: PRNG key.
      spec: an `envs.EnvSpec` (uses `obs_dim`, `act_dim`).
      config: a `NAFConfig`, or a trainer `config.Config`, from which `NAFConfig.of` reads it.
      hp: traced `HParams`.
    """
    config = config if isinstance(config, NAFConfig) else NAFConfig.of(config)
    static = NAFStatic(spec.obs_dim, spec.act_dim, config)
    net = static.network.init(key, jnp.zeros((1, static.obs_dim)))
    return AgentState(
        net=net,
        target=net,
        opt=optim.with_lr(optim.adam().init(net["params"]), hp.critic_lr),
        step=jnp.zeros((), jnp.int32),
        static=static,
    )


# Acting and evaluating ------------------------------------------------------------------------------


def heads(state: AgentState, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(V(x) [...], μ(x) [..., A], L(x) [..., A, A]) of the online network in inference mode."""
    v, mu, raw = state.static.network.apply(state.net, obs, train=False)
    return v, mu, tril(raw, state.static.act_dim)


def policy(state: AgentState, obs: jax.Array) -> jax.Array:
    """μ(x) = argmax_u Q(x, u).  obs: [..., O] -> [..., A] in [-1, 1]."""
    return state.static.network.apply(state.net, obs, train=False)[1]


def explore(state: AgentState, obs: jax.Array, eps: jax.Array) -> jax.Array:
    """Exploration action clip(μ(x) + ε̃, −1, 1).  obs: [E, O], eps: [E, A] -> [E, A].

    ε̃ = ε until `state.step` reaches `static.config.precision_noise_from` (never if -1), then
    ε̃ = L(x)⁻ᵀ ε (`precision_noise`). With Gaussian ε ~ N(0, σ²I) that is N(0, σ²·P(x)⁻¹), the
    paper's adaptive exploration with c = σ². With OU noise the process keeps running unshaped in
    the noise module (whitened coordinates) and each sample is mapped through the current state's
    L⁻ᵀ: the temporal correlation is kept and, for a fixed P, the marginal covariance is
    σ²/(1 − (1 − θ)²)·P⁻¹.
    """
    static = state.static
    _, mu, L = heads(state, obs)
    if static.config.precision_noise_from >= 0:
        eps = jnp.where(state.step >= static.config.precision_noise_from, precision_noise(L, eps), eps)
    return jnp.clip(mu + eps, -1.0, 1.0)


def value(state: AgentState, obs: jax.Array) -> jax.Array:
    """V(x) = max_u Q(x, u).  obs: [..., O] -> [...]."""
    return state.static.network.apply(state.net, obs, train=False)[0]


def q_value(state: AgentState, obs: jax.Array, u: jax.Array) -> jax.Array:
    """Q(x, u) = V(x) + A(x, u) in inference mode.  [..., O], [..., A] -> [...]."""
    v, mu, L = heads(state, obs)
    return v + advantage(mu, L, u)


# Learning -------------------------------------------------------------------------------------------


def td_target(state: AgentState, batch: Transition, hp: HParams) -> jax.Array:
    """y = r + γ·d·V'(x')  (Gu et al. 2016, Alg. 1), without gradient.

    V' is the target network's value head in inference mode; with `target_network=False` the online
    network stands in. Returns y: [B].
    """
    static = state.static
    variables = state.target if static.config.target_network else state.net
    v_next = static.network.apply(variables, batch.next_obs, train=False)[0]
    return jax.lax.stop_gradient(batch.reward + hp.gamma * batch.discount * v_next)


def loss(params: Any, state: AgentState, batch: Transition, y: jax.Array, hp: HParams):
    """L(θ) = mean_B (y − Q(x, u | θ))² + λ·½Σ‖W‖²  (Gu et al. 2016, Alg. 1; λ = critic_weight_decay).

    Q(x, u) = V(x) − ½ (u − μ(x))ᵀ L(x) L(x)ᵀ (u − μ(x)), networks in training mode.

    Returns:
      (loss, (td [], q [B], v [B], adv [B], log det P [B], variables with new batch statistics)).
    """
    static = state.static
    (v, mu, raw), new_vars = apply_train(static.network, {**state.net, "params": params}, batch.obs)
    L = tril(raw, static.act_dim)
    adv = advantage(mu, L, batch.action)
    q = v + adv
    td = jnp.mean(jnp.square(q - y))
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    total = td + hp.critic_weight_decay * l2_penalty(params)
    return total, (td, q, v, adv, log_det, new_vars)


def update(state: AgentState, batch: Transition, hp: HParams) -> tuple[AgentState, Metrics]:
    """One NAF step (Gu et al. 2016, Alg. 1, inner loop).

    1. y = r + γ·d·V'(x'),
    2. one Adam step (lr = `hp.critic_lr`) on mean_B (y − Q(x, u))² [+ L2],
    3. θ' ← τθ + (1 − τ)θ' (parameters and batch statistics).

    Args:
      state: `AgentState`.
      batch: `Transition` with leading axis [B].
      hp: traced `HParams` (uses critic_lr, critic_weight_decay, gamma, tau).
    Returns:
      (new state, metrics: losses/critic_loss (the TD loss), losses/q_values, losses/v_values,
      losses/advantage (mean A(x, u) ≤ 0 on the batch), losses/log_det_p (mean log det P(x))).
    """
    static = state.static
    y = td_target(state, batch, hp)
    grads, (td, q, v, adv, log_det, new_vars) = jax.grad(loss, has_aux=True)(
        state.net["params"], state, batch, y, hp
    )
    opt = optim.with_lr(state.opt, hp.critic_lr)
    updates, opt = optim.adam().update(grads, opt, state.net["params"])
    net = {**new_vars, "params": optax.apply_updates(state.net["params"], updates)}
    target = soft_update(state.target, net, hp.tau) if static.config.target_network else state.target
    state = state.replace(net=net, target=target, opt=opt, step=state.step + 1)
    metrics = {
        "losses/critic_loss": td,
        "losses/q_values": jnp.mean(q),
        "losses/v_values": jnp.mean(v),
        "losses/advantage": jnp.mean(adv),
        "losses/log_det_p": jnp.mean(log_det),
    }
    return state, metrics


# Preset and agent value ----------------------------------------------------------------------------


PAPER_DEFAULTS: dict[str, Any] = {
    "updates_per_step": 5,
    "actor_hidden": (200, 200),
    "critic_lr": 1e-3,
    "noise_sigma": 0.3,
    "critic_weight_decay": 0.0,
}
"""Config/HParams overrides of the `paper` preset for NAF (Gu et al. 2016, §6 and appendix).

The paper speaks to: 5 updates per env step (I = 5 in Alg. 1); two hidden layers of 200 ReLU
units per head; Adam with lr ∈ {1e-4, 1e-3, 1e-2} and exploration scale ∈ {0.1, 0.3, 1.0},
chosen per task from those grids. A single preset takes the middle of each grid (1e-3, 0.3).
Alg. 1's loss has no weight decay, so DDPG's critic L2 (1e-2) is switched off. Everything else
(γ, τ, minibatch 64, replay, batch norm, OU) is the DDPG paper's, as the NAF paper compares on
the same settings."""


def actor(state: AgentState) -> tuple[Actor, Variables]:
    """The policy μ(x) as an `Actor` network (the μ tower is one: tanh(mlp(x))) and its variables."""
    config = state.static.config
    variables = {kind: tree["mu"] for kind, tree in state.net.items()}  # params, [batch_stats]
    return Actor(state.static.act_dim, config.hidden, config.norm), variables


AGENT = Agent(
    name="naf",
    configure=NAFConfig.of,
    init=init,
    policy=policy,
    explore=explore,
    value=value,
    update=update,
    actor=actor,
)
"""NAF (Gu et al. 2016, Alg. 1)."""
