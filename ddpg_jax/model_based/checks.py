"""What model-based NAF can run, checked in Python before anything is traced (`validate_mb`).

The E parallel envs must be E episodes aligned in time: they start together at t = 0 and all reset
together, which holds when every episode has the same length and nothing terminates (DM Control /
Playground tasks). Tasks that terminate (Brax hopper, walker2d, ant, humanoid, the inverted
pendulums) are refused with a `ConfigError`. The alignment is also measured in the loop
(`health/episodes_aligned`).
"""

from __future__ import annotations

from typing import Any

from ddpg_jax.config import Config, ConfigError, MBConfig
from ddpg_jax.train import episode_length

# Brax tasks whose episodes end early ("terminate_when_unhealthy" and the pendulums' angle limit).
TERMINATING_BRAX = ("ant", "hopper", "humanoid", "inverted_pendulum", "inverted_double_pendulum", "walker2d")


def validate_mb(cfg: Config, mbcfg: MBConfig, env: Any) -> None:
    """Raise `ConfigError` (one line) for anything model-based NAF cannot run. Call before tracing."""
    if cfg.algo != "naf":
        raise ConfigError(f"model-based acceleration is for algo=naf, got algo={cfg.algo!r}")
    name = str(getattr(env.spec, "name", ""))
    task = name.split("/")[-1]
    terminates = getattr(env, "terminates", None)
    if terminates or (terminates is None and env.spec.source == "brax" and task in TERMINATING_BRAX):
        raise ConfigError(
            f"env {name!r} terminates episodes early; model-based NAF needs the {cfg.num_envs} envs to be "
            "episodes aligned in time (equal lengths, no termination: e.g. DM Control tasks)"
        )
    if getattr(env, "model", None) is None:
        raise ConfigError(f"env {name!r} has no model view (env.model); model-based NAF needs one")
    if cfg.episode_length and cfg.episode_length != env.spec.episode_length:
        raise ConfigError(
            f"episode_length={cfg.episode_length} but the env's is {env.spec.episode_length}: "
            "make the env with the same length"
        )
    T = episode_length(cfg, env)
    for key in ("imagination_steps", "imagination_every", "imagination_capacity"):
        if getattr(mbcfg, key) < 1:
            raise ConfigError(f"{key}={getattr(mbcfg, key)}; must be >= 1")
    if mbcfg.imagination_rollouts < 0 or mbcfg.imagination_episodes < -1:
        raise ConfigError("imagination_rollouts must be >= 0 and imagination_episodes >= -1")
    if mbcfg.imagination_steps > T:
        raise ConfigError(f"imagination_steps={mbcfg.imagination_steps} exceeds the episode length {T}")
    if mbcfg.imagination_capacity < mbcfg.imagination_steps * rollouts(cfg, mbcfg):
        raise ConfigError("imagination_capacity must hold one batch of rollouts (steps · rollouts)")
    if mbcfg.imagination_capacity < cfg.batch_size:
        raise ConfigError(f"imagination_capacity must be >= batch_size={cfg.batch_size}")
    if mbcfg.tvlg_ridge < 0 or mbcfg.tvlg_prior_weight < 0 or mbcfg.ilqg_noise_scale < 0:
        raise ConfigError("tvlg_ridge, tvlg_prior_weight and ilqg_noise_scale must be >= 0")
    if mbcfg.model == "nn":
        for key in ("nn_width", "nn_layers", "nn_updates"):
            if getattr(mbcfg, key) < 1:
                raise ConfigError(f"{key}={getattr(mbcfg, key)}; must be >= 1")
        if mbcfg.nn_capacity < 0:
            raise ConfigError(f"nn_capacity={mbcfg.nn_capacity}; must be >= 0 (0: replay_capacity)")
        if nn_capacity(cfg, mbcfg) < max(cfg.batch_size, cfg.num_envs):
            raise ConfigError(
                f"nn_capacity={nn_capacity(cfg, mbcfg)} must hold batch_size={cfg.batch_size} and "
                f"num_envs={cfg.num_envs} transitions"
            )
        if mbcfg.imagination_sample:
            raise ConfigError(
                "imagination_sample draws next states from the TVLG's noise model; model=nn is "
                "deterministic: use model=tvlg or imagination_sample=false"
            )
    if (
        mbcfg.model == "tvlg"
        and not mbcfg.tvlg_prior
        and mbcfg.tvlg_ridge == 0
        and cfg.num_envs < env.model.state_dim + env.spec.act_dim + 1
    ):
        raise ConfigError(
            f"num_envs={cfg.num_envs} episodes cannot fit a TVLG over n + m = "
            f"{env.model.state_dim + env.spec.act_dim} without tvlg_ridge > 0 or tvlg_prior"
        )


def rollouts(cfg: Config, mbcfg: MBConfig) -> int:
    """K, imagination rollouts per batch: `imagination_rollouts`, or m·E when that is 0."""
    return mbcfg.imagination_rollouts or mbcfg.imagination_every * cfg.num_envs


def nn_capacity(cfg: Config, mbcfg: MBConfig) -> int:
    """D, real transitions the NN model's ring holds: `nn_capacity`, or the replay's when 0."""
    return mbcfg.nn_capacity or cfg.replay_capacity
