"""A global neural-network dynamics model, the "-NN" comparison of Gu et al. 2016 (arXiv 1603.00748, §5).

One MLP of the residual x' − x, trained online by Adam on every real transition (`model_based`),
instead of the time-varying linear-Gaussian model refitted per batch (`control.tvlg`). iLQG plans on
its local linearisation (`nn_dynamics`).

Public: `NNModel`, `NNParams`, `make_nn_model`, `nn_dynamics`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from ddpg_jax import optim
from ddpg_jax.control.derivatives import Dynamics


class NNParams(NamedTuple):
    """Network weights and the (untrained) normalisation statistics of inputs and targets."""

    net: dict  # flax parameters
    in_mean: jax.Array  # [n+m]  of [x; u]
    in_std: jax.Array  # [n+m]
    out_mean: jax.Array  # [n]   of the residual x' − x
    out_std: jax.Array  # [n]


class NNModel(NamedTuple):
    """x' = x + out_std · net((z − in_mean) / in_std) + out_mean, z = [x; u], trained by Adam on the
    mean squared error of the normalised residual."""

    init: Callable[[jax.Array], NNParams]  # key -> params (identity normalisation)
    apply: Callable[[NNParams, jax.Array, jax.Array], jax.Array]  # (params, x [.., n], u [.., m]) -> x'
    loss: Callable[[NNParams, tuple], jax.Array]  # (params, (x, u, x_next)) -> []
    opt_init: Callable[[NNParams], optax.OptState]
    fit_step: Callable[..., tuple[NNParams, optax.OptState, jax.Array]]  # (params, opt_state, x, u, x')
    normalize: Callable[..., NNParams]  # (params, x, u, x', *, weights) -> stats set from data
    renormalize: Callable[..., NNParams]  # like normalize, the model's predictions kept unchanged


class _MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, z):
        for h in self.hidden:
            z = nn.relu(nn.Dense(h)(z))
        return nn.Dense(self.out)(z)


def make_nn_model(
    state_dim: int, act_dim: int, hidden: Sequence[int] = (200, 200), *, learning_rate: float = 1e-3
) -> NNModel:
    """A global MLP dynamics model predicting the residual x' − x (Gu et al. 2016, §5 "-NN" baseline).

    ReLU hidden layers `hidden`, linear output. Inputs and residual targets are standardised with
    statistics held in `NNParams` (identity after `init`; `normalize` sets them from data, and
    training never changes them). `renormalize` sets them too but re-expresses the first and last
    layers so that `apply` is unchanged — for a model trained online whose data drift
    (`renormalize` below). `loss` = mean over batch and dims of
    ((x' − x − out_mean)/out_std − net(ẑ))², i.e. the plain residual MSE under identity statistics.
    The learning rate lives in the optimiser state (`optax.inject_hyperparams`), so it can be traced:
    `opt_state.hyperparams["learning_rate"]`.

    Args:
      state_dim: n (state or observation size). act_dim: m. hidden: layer widths (static).
      learning_rate: Adam's initial step size.
    """
    n, m = int(state_dim), int(act_dim)
    if n < 1 or m < 0:
        raise ValueError(
            f"make_nn_model: state_dim={state_dim!r}, act_dim={act_dim!r}; expected n ≥ 1, m ≥ 0"
        )
    hidden = tuple(int(h) for h in hidden)
    net = _MLP(hidden, n)
    # Betas and eps compiled in (not state leaves), as for the agents: see `optim.adam`.
    opt = optim.adam()

    @jax.jit
    def init(key):
        net_params = net.init(key, jnp.zeros((n + m,), jnp.float32))["params"]
        return NNParams(net_params, jnp.zeros(n + m), jnp.ones(n + m), jnp.zeros(n), jnp.ones(n))

    def _residual_hat(params, x, u):
        z = (jnp.concatenate([x, u], axis=-1) - params.in_mean) / params.in_std
        return net.apply({"params": params.net}, z)

    def apply(params, x, u):
        return x + params.out_std * _residual_hat(params, x, u) + params.out_mean

    def loss(params, batch):
        x, u, x_next = batch
        target = (x_next - x - params.out_mean) / params.out_std
        return jnp.mean((_residual_hat(params, x, u) - target) ** 2)

    def opt_init(params):
        return optim.with_lr(opt.init(params.net), learning_rate)

    def fit_step(params, opt_state, x, u, x_next):
        def net_loss(net_params):
            return loss(params._replace(net=net_params), (x, u, x_next))

        value, grads = jax.value_and_grad(net_loss)(params.net)
        updates, opt_state = opt.update(grads, opt_state, params.net)
        return params._replace(net=optax.apply_updates(params.net, updates)), opt_state, value

    def _stats(x, u, x_next, weights, eps):
        z = jnp.concatenate([x, u], axis=-1).reshape(-1, n + m)
        r = (x_next - x).reshape(-1, n)
        w = jnp.ones(z.shape[:1], z.dtype) if weights is None else jnp.reshape(weights, (-1,)).astype(z.dtype)
        total = jnp.sum(w)
        denom = jnp.maximum(total, jnp.finfo(z.dtype).tiny)

        def moments(a):
            mean = w @ a / denom
            return mean, jnp.sqrt(w @ jnp.square(a - mean) / denom) + eps

        return total > 0, *moments(z), *moments(r)

    def normalize(params, x, u, x_next, eps=1e-6, *, weights=None):
        """Statistics of the data (rows weighted by `weights` [...] ≥ 0, e.g. a ring buffer's filled
        mask): mean and std + eps of z = [x; u] and of x' − x. No weight: params unchanged."""
        some, in_mean, in_std, out_mean, out_std = _stats(x, u, x_next, weights, eps)
        new = params._replace(in_mean=in_mean, in_std=in_std, out_mean=out_mean, out_std=out_std)
        return jax.tree.map(lambda a, b: jnp.where(some, a, b), new, params)

    def renormalize(params, x, u, x_next, eps=1e-6, *, weights=None):
        """`normalize`, with the first and last layers re-expressed so that `apply` is unchanged.

        With ẑ = (z − μ)/s (old) and ẑ' = (z − μ')/s' (new), the first layer ẑ W + b equals
        ẑ' W' + b' for W' = diag(s'/s) W, b' = b + ((μ' − μ)/s) W; the output o (x' = x + s_o o + μ_o)
        becomes o' = (s_o o + μ_o − μ_o')/s_o', i.e. W_L' = W_L diag(s_o/s_o'),
        b_L' = (s_o b_L + μ_o − μ_o')/s_o'. An exact reparameterisation up to rounding, except on
        dimensions whose old std was below 2·eps (constant in the old data, so the network holds no
        information about them): an input row is then kept rather than scaled by s'/s ≈ 1/eps, with
        the bias matched at the old constant value (b' gains ((μ' − μ)/s') W_j), so predictions are
        unchanged wherever the old model was defined; an output column keeps its weights and takes
        the new statistics plainly.
        """
        new = normalize(params, x, u, x_next, eps, weights=weights)
        tiny = 2.0 * eps
        net = dict(params.net)
        first, last = "Dense_0", f"Dense_{len(hidden)}"
        known_in = params.in_std > tiny
        scale_in = jnp.where(known_in, new.in_std / params.in_std, 1.0)
        # Kept rows are matched at the old constant value z_j = μ_j instead: shift by (μ' − μ)/s'.
        shift_in = (new.in_mean - params.in_mean) / jnp.where(known_in, params.in_std, new.in_std)
        W, b = net[first]["kernel"], net[first]["bias"]
        net[first] = {**net[first], "kernel": scale_in[:, None] * W, "bias": b + shift_in @ W}
        known_out = (params.out_std > tiny) & (new.out_std > tiny)
        scale_out = jnp.where(known_out, params.out_std / new.out_std, 1.0)
        W, b = net[last]["kernel"], net[last]["bias"]
        b_new = jnp.where(known_out, (params.out_std * b + params.out_mean - new.out_mean) / new.out_std, b)
        net[last] = {**net[last], "kernel": W * scale_out[None, :], "bias": b_new}
        return new._replace(net=type(params.net)(net) if not isinstance(params.net, dict) else net)

    return NNModel(init, apply, loss, opt_init, fit_step, normalize, renormalize)


def nn_dynamics(model: NNModel, params: NNParams) -> Dynamics:
    """The NN model as `dynamics(x, u, t) -> x'` for `ilqg.ilqr` (time-invariant: t is ignored).

    iLQG linearises it along its nominal trajectory with `jax.jacfwd` (`ilqg.ilqr` does so for any
    dynamics), so the TVLG it plans on is the NN's local linearisation, F_t = ∂x'/∂[x; u] at (X_t, U_t).
    """

    def dynamics(x, u, t):
        del t
        return model.apply(params, x, u)

    return dynamics
