"""Flax modules: the deterministic actor, the Q critic (Lillicrap et al. 2015, §7) and the MLP tower.

* Actor μ(s): MLP with ReLU, tanh output so actions lie in [-1, 1].
* Critic Q(s, a): the action enters at the second hidden layer.
* Initialisation: final layer weights and biases U[-3e-3, 3e-3]; all other layers U[-1/√f, 1/√f]
  with f the layer's fan-in.
* Normalisation `norm`:
  - "batch": batch norm on the state input and after every actor layer, and on the critic's layers
    before the action input (the paper);
  - "layer": layer norm after each hidden dense layer (before the ReLU), common in fast recipes;
  - "none".

Batch norm runs on batch statistics when `train=True` (gradient steps) and on running averages when
`train=False` (acting, targets, evaluation).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ddpg_jax import normalizer

FINAL_INIT = 3e-3


def fan_in_uniform(scale: float | None = None):
    """U[-s, s] with s = `scale`, or s = 1/√fan_in when `scale` is None (works for kernels and biases)."""

    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32, fan_in: int | None = None) -> jax.Array:
        s = scale if scale is not None else 1.0 / jnp.sqrt(fan_in if fan_in is not None else shape[0])
        return jax.random.uniform(key, shape, dtype, -s, s)

    return init


class Dense(nn.Module):
    """Dense layer with the paper's uniform initialisation of kernel and bias.

    `bf16`: the product runs on bfloat16 inputs and kernel with float32 accumulation and output
    (parameters, bias and everything after stay float32)."""

    features: int
    final: bool = False
    bf16: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        scale = FINAL_INIT if self.final else 1.0 / float(fan_in) ** 0.5
        kernel = self.param("kernel", fan_in_uniform(scale), (fan_in, self.features))
        bias = self.param("bias", fan_in_uniform(scale), (self.features,))
        if self.bf16:
            bf = jnp.bfloat16
            return jnp.dot(x.astype(bf), kernel.astype(bf), preferred_element_type=jnp.float32) + bias
        return x @ kernel + bias


def make_norm(kind: str, train: bool, name: str) -> nn.Module | None:
    if kind == "batch":
        # momentum 0.99 ≈ the running averages of the paper's reference implementations.
        return nn.BatchNorm(use_running_average=not train, momentum=0.99, epsilon=1e-5, name=name)
    if kind == "layer":
        return nn.LayerNorm(name=name)
    return None


def mlp(
    x: jax.Array, features: int, hidden: Sequence[int], norm: str, train: bool, bf16: bool = False
) -> jax.Array:
    """The tower shared by the actor and NAF's heads, built inside the calling module's scope:
    [batch norm on the input] → (Dense → norm → ReLU) per hidden width → Dense(features), the last
    layer with the paper's U[-3e-3, 3e-3] initialisation. Submodules are named `bn_in`, `dense_i`,
    `norm_i` and `out` (checkpoints rely on these names). x: [..., F] -> [..., features]."""
    if norm == "batch":
        x = make_norm("batch", train, "bn_in")(x)
    for i, width in enumerate(hidden):
        x = Dense(width, bf16=bf16, name=f"dense_{i}")(x)
        layer_norm = make_norm(norm, train, f"norm_{i}")
        if layer_norm is not None:
            x = layer_norm(x)
        x = nn.relu(x)
    return Dense(features, final=True, bf16=bf16, name="out")(x)


class MLP(nn.Module):
    """`mlp` as a module (NAF's value, μ and L heads).  obs: [..., O] -> [..., features]."""

    features: int
    hidden: tuple[int, ...] = (200, 200)
    norm: str = "batch"
    bf16: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, train: bool = False) -> jax.Array:
        return mlp(obs, self.features, self.hidden, self.norm, train, self.bf16)


class Actor(nn.Module):
    """μ(s) = tanh(mlp(s)) ∈ [-1, 1]^A.  obs: [..., O] -> action [..., A].

    With `obs_norm`, the observation is first normalised by running statistics read from the
    variable collection "obs_norm" ({"mean": [O], "var": [O]}; `normalizer.normalize`): how a
    policy trained with `Config.obs_norm` is exported (`agents.normalized`)."""

    act_dim: int
    hidden: tuple[int, ...] = (400, 300)
    norm: str = "batch"
    bf16: bool = False
    obs_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, train: bool = False) -> jax.Array:
        if self.obs_norm:
            size = (obs.shape[-1],)
            mean = self.variable("obs_norm", "mean", jnp.zeros, size).value
            var = self.variable("obs_norm", "var", jnp.ones, size).value
            obs = normalizer.normalize(normalizer.RunningStats(mean, var, jnp.ones(())), obs)
        return jnp.tanh(mlp(obs, self.act_dim, self.hidden, self.norm, train, self.bf16))


class Critic(nn.Module):
    """Q(s, a).  obs: [..., O], action: [..., A] -> [...], or logits [..., atoms] when `atoms` > 0
    (a distributional critic over a fixed support, `agents.distributional`).

    The action joins at the second hidden layer; with `norm="batch"` only the layers before it are
    batch-normalised (the state input and the first hidden layer), as in the paper.
    """

    hidden: tuple[int, ...] = (400, 300)
    norm: str = "batch"
    atoms: int = 0
    bf16: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, train: bool = False) -> jax.Array:
        x = obs
        if self.norm == "batch":
            x = make_norm("batch", train, "bn_in")(x)
        x = Dense(self.hidden[0], bf16=self.bf16, name="dense_0")(x)
        norm = make_norm(self.norm, train, "norm_0")
        if norm is not None:
            x = norm(x)
        x = nn.relu(x)
        x = jnp.concatenate([x, action], axis=-1)
        for i, width in enumerate(self.hidden[1:], start=1):
            x = Dense(width, bf16=self.bf16, name=f"dense_{i}")(x)
            if self.norm == "layer":
                x = nn.LayerNorm(name=f"norm_{i}")(x)
            x = nn.relu(x)
        out = Dense(max(self.atoms, 1), final=True, bf16=self.bf16, name="out")(x)
        return out if self.atoms else out[..., 0]


def apply_train(module: nn.Module, variables: dict, *args: jax.Array) -> tuple[Any, dict]:
    """`module` in training mode (`train=True`): returns (output, variables with the batch-norm
    statistics it updated; the same variables when it has none)."""
    if "batch_stats" not in variables:
        return module.apply(variables, *args, train=True), variables
    out, updates = module.apply(variables, *args, train=True, mutable=["batch_stats"])
    return out, {**variables, "batch_stats": updates["batch_stats"]}
