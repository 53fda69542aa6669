"""Optimal control and learned dynamics, independent of agents and of the training loop.

- `ilqr` — iLQR with box-constrained controls (Tassa et al. 2012, 2014), built from `derivatives`
  (rollouts, forward-mode linearisation) and `backward` (the regularised backward pass, the box QP);
- `mpc` — receding-horizon iLQR over an episode, optionally seeded by `sampling` at each step;
- `sampling` — MPPI and CEM over open-loop control sequences (no gradients, vmapped rollouts);
- `controller` — the iLQG time-varying linear-Gaussian policy of a solution;
- `tvlg` — time-varying linear-Gaussian dynamics fitted from episodes, with a pooled GMM prior;
- `nn_model` — a global MLP dynamics model (the NAF paper's "-NN");
- `costs` — per-task planner costs and settings.

`ddpg_jax.ilqg` and `ddpg_jax.dynamics` gather the public names of the first four and the next two.
"""
