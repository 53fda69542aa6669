"""Fitted dynamics for model-based NAF (Gu et al. 2016, §5): the public names of `control.tvlg`
(time-varying linear-Gaussian fits with a pooled prior) and `control.nn_model` (the "-NN" model).

    from ddpg_jax import dynamics
    tvlg = dynamics.fit_tvlg(X, U)               # X [N, T+1, n], U [N, T, m] -> F [T, n, n+m], f [T, n], cov
    nn = dynamics.make_nn_model(n, m, (200, 200))

This module keeps the import path that code written against it uses.
"""

from ddpg_jax.control.nn_model import NNModel, NNParams, make_nn_model, nn_dynamics
from ddpg_jax.control.tvlg import (
    TVLG,
    Prior,
    as_dynamics,
    fit_prior,
    fit_tvlg,
    log_likelihood,
    predict,
    sample,
)

__all__ = [
    "TVLG",
    "NNModel",
    "NNParams",
    "Prior",
    "as_dynamics",
    "fit_prior",
    "fit_tvlg",
    "log_likelihood",
    "make_nn_model",
    "nn_dynamics",
    "predict",
    "sample",
]
