"""Presets: functions `(env, algo) -> (Config, HParams)`, the recipes a run starts from.

* `paper` — Lillicrap et al. 2015 exactly (and the NAF paper's settings where it speaks, for NAF);
* `fast` — tuned for wall-clock on one GPU (many envs, layer norm, Gaussian noise);
* `td3` — Fujimoto et al. 2018.

`--set KEY=VALUE` (`host.overrides`) then changes single fields of either.
"""

from __future__ import annotations

import dataclasses

from ddpg_jax.agents import naf
from ddpg_jax.config import ALGOS, CONFIG_KEYS, HPARAM_KEYS, PRESETS, Config, ConfigError, HParams


def paper(env: str, algo: str = "ddpg") -> tuple[Config, HParams]:
    """Lillicrap et al. 2015, §7 ("Experiment details"), exactly.

    400-300 ReLU, Adam 1e-4 / 1e-3, critic L2 1e-2, gamma 0.99, tau 0.001, minibatch 64, replay 1e6,
    batch norm, OU(theta 0.15, sigma 0.2), one env and one update per env step.
    """
    cfg = Config(
        env=env,
        algo=algo,
        preset="paper",
        total_steps=1_000_000,
        num_envs=1,
        batch_size=64,
        replay_capacity=1_000_000,
        warmup_steps=10_000,
        updates_per_step=1,
        norm="batch",
        noise="ou",
        eval_every=10_000,
        eval_episodes=10,
    )
    return cfg, HParams()


def fast(env: str, algo: str = "ddpg") -> tuple[Config, HParams]:
    """Tuned for wall-clock on one GPU: many envs, layer norm, Gaussian noise, UTD 1/8; for DDPG and
    TD3 also 3-step returns, per-env exploration scales σ_e ~ U[0.05, 0.4] and the actor's
    pre-activation penalty λ = 1e-2.

    Chosen by measurement (benchmarks/RESULTS.md, "The recipe search on the GPU"): on an H200,
    cartpole_swingup, 3 seeds vmapped, these reached return 800 in 3 of 3 seeds after a median
    124 928 env steps and 6.2 s of training, every seed stable after (median of the later
    evaluations ≥ 1.0 × 800), where the same preset without the three (the `fast` of sessions 1–16)
    reached it in 2 of 3 after 364 544 steps and 18.1 s, one seed falling back to 0.86 × 800; and
    1 024 envs × batch 4 096 with the three reached it in 1 of 3 within 2.1 M steps. On this
    repository's CPU, 5 seeds × 300 K steps: 5 of 5 seeds above 700 from 185 K steps on, where the
    old preset brought 1 of 5 to 800 (falling back to 0.3 × 800 after) and, with n-step returns and
    per-env σ but no penalty, one seed sat at 40, its actor saturated at μ ≡ −1. The update kernel runs at
    ~5 K updates/s at batch 256 whatever the env count, so env steps/s grow with num_envs at a
    fixed update-to-data ratio. The same preset is the default CPU job (`make train`). NAF keeps
    the one-step, one-σ settings (its recipe is not re-measured).
    """
    cfg = Config(
        env=env,
        algo=algo,
        preset="fast",
        total_steps=300_000,
        num_envs=128,
        batch_size=256,
        replay_capacity=1_000_000,
        warmup_steps=5_000,
        updates_per_step=16,
        actor_hidden=(256, 256),
        critic_hidden=(256, 256),
        norm="layer",
        noise="gaussian",
        # An evaluation (1 000 sequential steps, ~0.4 s on an H100 whatever the env count) costs
        # more than 10 K env steps of training on cartpole: every 30 K it costs less (issue #19).
        # Auto: one episode per training env on the GPU, where 128 cost what 8 did and the
        # evaluation replays the chunk's batched physics instead of tracing it again (4.5 s of
        # cartpole's cold start on an H100), an inline evaluation's groups within 512 envs; 8 on
        # the CPU (`Config.eval_envs`).
        eval_every=30_000,
        eval_episodes=0,
        # Auto: inside the chunk on the GPU, where a separate evaluation cost more than the chunk on
        # cheetah (2.8 s after 1.2 s) and cheetah's cold compile was 45.8 s with its program, 22.3 s
        # without (benchmarks/RESULTS.md, sessions 20-21); separate on the CPU, where it is 0.6 %
        # of training and reports after every chunk.
        eval_inline="auto",
    )
    # Learning rates 1e-3 and tau 0.01: on the CPU default job (150 K steps, seed 0) these reached
    # 689 where 3e-4 / 0.005 (the setting of the GPU rows in RESULTS.md) peaked at 237.
    hp = HParams(actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, tau=1e-2, noise_sigma=0.2)
    if algo in ("ddpg", "td3"):
        # A seed whose actor saturates (|z| ≫ 1 under tanh) gets no policy gradient and stays there:
        # one of five on cartpole with n-step returns and per-env σ but no penalty; n-step returns
        # hold what the seeds learn, the σ range finds the swing-up in more of them.
        cfg = dataclasses.replace(cfg, n_step=3, noise_sigma_min=0.05, noise_sigma_max=0.4)
        hp = hp._replace(actor_preact_l2=1e-2)
        by_task = FAST_BY_TASK.get(env, {})  # Config fields and HParams (gamma) alike
        cfg = dataclasses.replace(cfg, **{k: v for k, v in by_task.items() if k not in HParams._fields})
        hp = hp._replace(**{k: v for k, v in by_task.items() if k in HParams._fields})
    return cfg, hp


FAST_BY_TASK: dict[str, dict] = {
    # Where the physics is the step's cost, more envs and fewer, larger updates: MJX steps 1 024
    # cheetahs in about the time of 128 (H200, RESULTS.md session 20), while on cartpole 1 024 envs ×
    # batch 4 096 reached 800 in 1 of 3 seeds within 2.1 M env steps (the recipe above: 3 of 3 after
    # 125 K). On an H100, cheetah_run, 2 seeds vmapped (RESULTS.md, session 22): 600 after a median
    # 39.1 s of training and 1.69 M env steps, against 44.3 s and 4.18 M for 1 024 envs × 4 updates
    # of 4 096; solo, the 128-env recipe took 103.2 s to 600, 32.0 s of it compiling. A discount of
    # 0.97 (FastTD3's on CheetahRun), same call, 2 seeds (session 25): 39.2 s and 1.69 M against
    # 46.1 s and 2.10 M with 0.99, both seeds sooner and stable (session 22's 0.99 on another H100:
    # 39.1 s and 1.69 M — one pair is within the spread of seeds across machines).
    # Measured for DDPG on cheetah_run only.
    "cheetah_run": dict(
        num_envs=512,
        updates_per_step=8,
        batch_size=2048,
        eval_every=100_000,
        total_steps=3_000_000,
        gamma=0.97,
    ),
    # The generic 300 K steps leave hopper_stand unlearned (R_av 0.005, final returns 1-7); 2.5 M,
    # the paper's budget, gave R_av 1.346 [0.740, 1.837] over 5 seeds, 3 of them at 875-899 (H200,
    # 237 s of training for the five seeds in one program; RESULTS.md, session 34). Measured for
    # DDPG only.
    "hopper_stand": dict(total_steps=2_500_000),
    # The reward is sparse (upright only) and the motor too weak to lift the pole in one swing: a
    # policy must pump energy over several swings before it sees any reward. White Gaussian noise
    # found that in none of 5 seeds at 300 K steps (R_av -0.001) and in 1 of 2, late, at 1.2 M
    # (RESULTS.md, sessions 17-23). OU noise with a slow mean reversion θ = 0.02 (correlation time
    # ~1/θ = 50 control steps against ~7 at the paper's θ 0.15; at one σ, a stationary std 2.6× as
    # large: the two effects are not told apart) does. On the CPU, 5 seeds, 600 K steps: all
    # five swing up (finals 821-890), R_av 0.999 [0.978, 1.023], where θ 0.15 (2 seeds, vmapped with
    # two of θ 0.02) held only starts near the top (RESULTS.md, session 35). Measured for DDPG only.
    "pendulum_swingup": dict(noise="ou", noise_theta=0.02, total_steps=600_000),
}
"""Per-task settings of `fast` for DDPG and TD3 (config fields and hyperparameters), over the recipe above."""


def td3(env: str, algo: str = "td3") -> tuple[Config, HParams]:
    """Fujimoto et al. 2018: twin critics, target policy smoothing, delayed actor updates.

    The TD3 paper's settings: 400-300, Adam 1e-3 for both, batch 100, tau 0.005, Gaussian exploration
    sigma 0.1, target noise 0.2 clipped at 0.5, policy delay 2, no batch norm, no weight decay.
    """
    cfg = Config(
        env=env,
        algo="td3",
        preset="td3",
        total_steps=1_000_000,
        num_envs=1,
        batch_size=100,
        replay_capacity=1_000_000,
        warmup_steps=10_000,
        updates_per_step=1,
        norm="none",
        noise="gaussian",
        twin_critics=True,
        policy_delay=2,
        target_smoothing=True,
        eval_every=10_000,
        eval_episodes=10,
    )
    hp = HParams(actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, tau=5e-3, noise_sigma=0.1)
    return cfg, hp


_PRESETS = {"paper": paper, "fast": fast, "td3": td3}


def make_preset(preset: str, env: str, algo: str) -> tuple[Config, HParams]:
    """Return the preset's (Config, HParams) for `env` and `algo`; TD3 switches get set for td3."""
    if preset not in _PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}; choose one of {', '.join(ALGOS)}")
    cfg, hp = _PRESETS[preset](env, algo)
    cfg = dataclasses.replace(cfg, algo=algo)
    if algo == "naf" and preset == "paper":
        over = naf.PAPER_DEFAULTS
        cfg = dataclasses.replace(cfg, **{k: v for k, v in over.items() if k in CONFIG_KEYS})
        hp = hp._replace(**{k: v for k, v in over.items() if k in HPARAM_KEYS})
    if algo == "td3" and preset != "td3":
        cfg = dataclasses.replace(cfg, twin_critics=True, policy_delay=2, target_smoothing=True)
    return cfg, hp
