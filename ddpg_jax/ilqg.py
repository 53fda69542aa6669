"""iLQR / iLQG (Tassa et al. 2012): the public names of `ddpg_jax.control`'s solver, MPC and controller.

    from ddpg_jax import ilqg
    res = ilqg.ilqr(dynamics, cost, x0, U0)     # X [T+1, n], U [T, m], K [T, m, n], k [T, m], cost, …
    ep = ilqg.mpc(dynamics, cost, x0, U_init, horizon=H, steps=S)
    # an episode of 2S steps in two segments, equal to it whole:
    a = ilqg.mpc(dynamics, cost, x0, U_init, horizon=H, steps=S, episode_steps=2 * S)
    b = ilqg.mpc(dynamics, cost, None, None, horizon=H, steps=S, resume=a.carry, start=S, episode_steps=2 * S)
    ctrl = ilqg.tvlg_controller(res)            # u_t ~ N(U_t + K_t (x − X_t), c · Q̃_uu⁻¹)

The code lives in `control.ilqr`, `control.derivatives`, `control.backward`, `control.mpc` and
`control.controller`; this module keeps the import path that code written against it uses.
"""

from ddpg_jax.control.backward import box_qp
from ddpg_jax.control.controller import (
    TVLGController,
    sample_tvlg_action,
    tvlg_controller,
    tvlg_covariance,
    tvlg_mean,
)
from ddpg_jax.control.derivatives import Cost, Derivatives, Dynamics, linearize, rollout
from ddpg_jax.control.ilqr import History, ILQRResult, Reason, ilqr
from ddpg_jax.control.mpc import MPCCarry, MPCResult, mpc

__all__ = [
    "Cost",
    "Derivatives",
    "Dynamics",
    "History",
    "ILQRResult",
    "MPCCarry",
    "MPCResult",
    "Reason",
    "TVLGController",
    "box_qp",
    "ilqr",
    "linearize",
    "mpc",
    "rollout",
    "sample_tvlg_action",
    "tvlg_controller",
    "tvlg_covariance",
    "tvlg_mean",
]
