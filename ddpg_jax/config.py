"""Static `Config`, traced `HParams`, the presets, and eager validation.

Two kinds of configuration (DESIGN.md):

* `Config` is frozen and **static**: anything that changes a shape or a loop length. Changing it
  recompiles. It is validated in Python before anything is traced.
* `HParams` is a NamedTuple of scalars that are **traced**: sweeps vmap over it and changing it never
  recompiles.

A preset is a function `(env, algo) -> (Config, HParams)`; `--set KEY=VALUE` then overrides single
fields of either, by name.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

ALGOS = ("ddpg", "td3", "naf")
NORMS = ("batch", "layer", "none")
NOISES = ("ou", "gaussian", "none")
PRESETS = ("paper", "fast", "td3")


class ConfigError(ValueError):
    """Bad user input: reported as one line on stderr with exit code 2, before anything compiles."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything that fixes the compiled program. Hashable; changing a field recompiles."""

    env: str = "cartpole_swingup"
    """Task id from `envs.names()`."""
    algo: str = "ddpg"
    """Agent: ddpg, td3 or naf."""
    preset: str = "fast"
    """Preset the config came from (recorded, not interpreted)."""
    total_steps: int = 100_000
    """Environment steps to train for, summed over the parallel envs."""
    num_envs: int = 1
    """Parallel training environments stepped together (vmapped)."""
    batch_size: int = 64
    """Minibatch size of each gradient update."""
    replay_capacity: int = 1_000_000
    """Transitions the replay buffer holds (across all envs)."""
    warmup_steps: int = 10_000
    """Environment steps of uniformly random actions before the first update."""
    updates_per_step: int = 1
    """Gradient updates per vectorised env step (update-to-data ratio = this / num_envs)."""
    actor_hidden: tuple[int, ...] = (400, 300)
    """Hidden layer widths of the actor (DDPG/TD3) or of each NAF head."""
    critic_hidden: tuple[int, ...] = (400, 300)
    """Hidden layer widths of the critic; the action enters at the second layer."""
    norm: str = "batch"
    """Normalisation inside the networks: batch (the paper), layer, or none."""
    target_network: bool = True
    """Use slowly tracking target networks (False: targets are the online networks — an ablation)."""
    noise: str = "ou"
    """Exploration noise: ou (Ornstein-Uhlenbeck), gaussian, or none."""
    naf_precision_noise_after: int = -1
    """NAF: from this env step on, exploration noise has covariance σ²·P(x)⁻¹ (Gu et al. 2016); -1: never."""
    twin_critics: bool = False
    """TD3: two critics and the min of their targets."""
    policy_delay: int = 1
    """TD3: update the actor and targets once every this many critic updates."""
    target_smoothing: bool = False
    """TD3: clipped Gaussian noise on the target action."""
    eval_every: int = 10_000
    """Environment steps between evaluations of the deterministic policy; also the chunk length."""
    eval_episodes: int = 10
    """Separate evaluation environments, one episode each, per evaluation."""
    checkpoint_every: int = 5
    """Save a checkpoint every this many chunks (and at the end)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""
    episode_length: int = 0
    """Override the task's episode length (0: the task's own)."""

    # Derived sizes ---------------------------------------------------------------------------
    @property
    def steps_per_chunk(self) -> int:
        """Vectorised env steps (loop iterations) between two evaluations."""
        return max(1, self.eval_every // self.num_envs)

    @property
    def warmup_iterations(self) -> int:
        return math.ceil(self.warmup_steps / self.num_envs)

    @property
    def num_chunks(self) -> int:
        learn_iters = max(0, math.ceil(self.total_steps / self.num_envs) - self.warmup_iterations)
        return max(1, math.ceil(learn_iters / self.steps_per_chunk))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class HParams(NamedTuple):
    """Traced hyperparameters: scalars (or `[R]` arrays when vmapped over a sweep's runs)."""

    actor_lr: Any = 1e-4
    critic_lr: Any = 1e-3
    critic_weight_decay: Any = 1e-2
    gamma: Any = 0.99
    tau: Any = 1e-3
    noise_sigma: Any = 0.2
    noise_theta: Any = 0.15
    target_noise: Any = 0.2
    target_noise_clip: Any = 0.5
    mb_policy_prob: Any = 0.5
    """Model-based NAF with iLQG exploration: p, the probability that an episode follows the NAF
    policy rather than the iLQG controller (Gu et al. 2016, Alg. 2); unused otherwise."""

    def as_arrays(self) -> HParams:
        return HParams(*(jnp.asarray(v, jnp.float32) for v in self))

    def to_dict(self) -> dict[str, float]:
        return {k: float(np.asarray(v)) for k, v in self._asdict().items()}


CONFIG_KEYS = tuple(f.name for f in dataclasses.fields(Config))
HPARAM_KEYS = HParams._fields


# Presets ------------------------------------------------------------------------------------------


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
    """Tuned for wall-clock on one GPU: many envs, layer norm, Gaussian noise, UTD 1/8.

    Chosen by measurement on an H100 (benchmarks/RESULTS.md): on cartpole_swingup the update kernel
    runs at ~5 K updates/s whatever the env count, so env steps/s grow with num_envs at a fixed
    update-to-data ratio; 128 envs × 16 updates per step reached return 800 after 245 K env steps,
    13 s of training. The same preset is the default CPU job (`make train`).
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
        eval_every=10_000,
        eval_episodes=8,
    )
    # Learning rates 1e-3 and tau 0.01: on the CPU default job (150 K steps, seed 0) these reached
    # 689 where 3e-4 / 0.005 (the setting of the GPU rows in RESULTS.md) peaked at 237.
    hp = HParams(actor_lr=1e-3, critic_lr=1e-3, critic_weight_decay=0.0, tau=1e-2, noise_sigma=0.2)
    return cfg, hp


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
        from ddpg_jax import naf  # local: naf imports config

        over = naf.paper_defaults()
        cfg = dataclasses.replace(cfg, **{k: v for k, v in over.items() if k in CONFIG_KEYS})
        hp = hp._replace(**{k: v for k, v in over.items() if k in HPARAM_KEYS})
    if algo == "td3" and preset != "td3":
        cfg = dataclasses.replace(cfg, twin_critics=True, policy_delay=2, target_smoothing=True)
    return cfg, hp


# Overrides and validation --------------------------------------------------------------------------


def _parse_value(key: str, text: str, current: Any) -> Any:
    try:
        if isinstance(current, bool):
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(current, int):
            return int(float(text)) if float(text).is_integer() else int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, tuple):
            return tuple(int(v) for v in text.replace("x", ",").split(",") if v)
        return text
    except ValueError:
        kind = type(current).__name__
        raise ConfigError(f"--set {key}={text}: expected a value of type {kind}") from None


def apply_overrides(cfg: Config, hp: HParams, items: list[str] | dict[str, str]) -> tuple[Config, HParams]:
    """Apply `KEY=VALUE` overrides to the static config or the traced hyperparameters."""
    pairs = items.items() if isinstance(items, dict) else [_split_item(i) for i in items]
    cfg_updates: dict[str, Any] = {}
    hp_updates: dict[str, Any] = {}
    for key, text in pairs:
        key = key.replace("-", "_")
        if key in HPARAM_KEYS:
            hp_updates[key] = _parse_value(key, str(text), 0.0)
        elif key in CONFIG_KEYS:
            cfg_updates[key] = _parse_value(key, str(text), getattr(cfg, key))
        else:
            allowed = ", ".join(sorted(CONFIG_KEYS + HPARAM_KEYS))
            raise ConfigError(f"unknown key {key!r} in --set; allowed: {allowed}")
    return dataclasses.replace(cfg, **cfg_updates), hp._replace(**hp_updates)


def _split_item(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
    key, value = item.split("=", 1)
    return key.strip(), value.strip()


def validate(cfg: Config, hp: HParams) -> None:
    """Raise `ConfigError` (one line) for anything that cannot run. Call before tracing."""
    if cfg.algo not in ALGOS:
        raise ConfigError(f"algo={cfg.algo!r}; choose one of {', '.join(ALGOS)}")
    if cfg.norm not in NORMS:
        raise ConfigError(f"norm={cfg.norm!r}; choose one of {', '.join(NORMS)}")
    if cfg.noise not in NOISES:
        raise ConfigError(f"noise={cfg.noise!r}; choose one of {', '.join(NOISES)}")
    for name in (
        "total_steps",
        "num_envs",
        "batch_size",
        "replay_capacity",
        "updates_per_step",
        "eval_every",
        "eval_episodes",
        "policy_delay",
        "checkpoint_every",
        "keep_checkpoints",
    ):
        value = getattr(cfg, name)
        if value < 1:
            raise ConfigError(f"{name}={value}; must be >= 1")
    if cfg.naf_precision_noise_after < -1:
        raise ConfigError(
            f"naf_precision_noise_after={cfg.naf_precision_noise_after}; must be >= -1 (-1: off)"
        )
    if cfg.warmup_steps < 0 or cfg.episode_length < 0:
        raise ConfigError("warmup_steps and episode_length must be >= 0")
    if any(h < 1 for h in cfg.actor_hidden + cfg.critic_hidden) or not cfg.actor_hidden:
        raise ConfigError("hidden layer widths must be >= 1")
    if len(cfg.critic_hidden) < 2 and cfg.algo != "naf":
        raise ConfigError("critic_hidden needs at least two layers (the action enters at the second)")
    if cfg.replay_capacity < 2 * cfg.num_envs:
        raise ConfigError(f"replay_capacity={cfg.replay_capacity} must be >= 2 * num_envs={2 * cfg.num_envs}")
    if cfg.batch_size > cfg.replay_capacity:
        raise ConfigError(f"batch_size={cfg.batch_size} exceeds replay_capacity={cfg.replay_capacity}")
    if cfg.warmup_steps < cfg.batch_size and cfg.warmup_steps < cfg.total_steps:
        # Sampling before `batch_size` transitions exist would repeat a handful of transitions.
        raise ConfigError(f"warmup_steps={cfg.warmup_steps} must be >= batch_size={cfg.batch_size}")
    values = {k: np.asarray(v) for k, v in hp._asdict().items()}
    for k, v in values.items():
        if not np.all(np.isfinite(v)):
            raise ConfigError(f"{k}={v}; must be finite")

    def bad(name: str, ok: np.ndarray, allowed: str) -> None:
        if not np.all(ok):
            raise ConfigError(f"{name}={values[name].tolist()}; must be in {allowed}")

    bad("tau", (values["tau"] > 0) & (values["tau"] <= 1), "(0, 1]")
    bad("gamma", (values["gamma"] >= 0) & (values["gamma"] < 1), "[0, 1)")
    bad("actor_lr", values["actor_lr"] > 0, "(0, inf)")
    bad("critic_lr", values["critic_lr"] > 0, "(0, inf)")
    bad("critic_weight_decay", values["critic_weight_decay"] >= 0, "[0, inf)")
    bad("noise_sigma", values["noise_sigma"] >= 0, "[0, inf)")
    bad("noise_theta", (values["noise_theta"] >= 0) & (values["noise_theta"] <= 1), "[0, 1]")
    bad("target_noise", values["target_noise"] >= 0, "[0, inf)")
    bad("target_noise_clip", values["target_noise_clip"] >= 0, "[0, inf)")
    bad("mb_policy_prob", (values["mb_policy_prob"] >= 0) & (values["mb_policy_prob"] <= 1), "[0, 1]")
