"""Memory (issue #8, figure 8): replay bytes per transition and the seeds that fit on one card.

Row ``replay``: the trainer's replay (`replay.make_replay` for the run's Config) sized from its
actual arrays (`jax.eval_shape` of its `init`: nothing is allocated), in bytes per stored
transition, beside `replay.bytes_per_transition`'s formula, a naive buffer that stores next_obs
too, (2·O + A + 2)·4 B, and the issue's (O + A + 2)·4 B.

Row ``carry``: one run's whole training carry (agent, replay, envs, noise, keys) by component.

Rows ``program``: the compiled vmapped chunk (`jax.vmap(trainer.chunk)`, donated carry, as
`run.drive` compiles it) for R seeds, from XLA's `memory_analysis()` (arguments, outputs, aliased,
temporaries; nothing runs). Peak ≈ arguments + temporaries + outputs − aliased.

Row ``seeds``: peak bytes as fixed + R·per-seed (fitted through the program rows, or the carry
alone with ``--no-compile``), and the largest R that fits in the device's `memory_stats()`
bytes_limit (what this process may allocate) and in a nominal 80 GiB card; cross-checked against
`host.memory.bytes_per_run` (the sweep's own estimate) and `host.memory.available_bytes`.
``--tiny`` runs CPU sizes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import Rows
from experiments.bench.compile_time import configure_xla

F32 = 4
NOMINAL_CARD_GIB = 80.0


def tree_bytes(tree) -> int:
    """Bytes of every array (or ShapeDtypeStruct) leaf; typed PRNG keys count their key data."""
    total = 0
    for leaf in jax.tree.leaves(tree):
        dtype = leaf.dtype
        if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            itemsize = jax.eval_shape(jax.random.key_data, jax.random.key(0)).size * 4
        else:
            itemsize = np.dtype(dtype).itemsize
        total += math.prod(leaf.shape) * itemsize
    return int(total)


def program_memory(trainer, hp, seeds: int) -> dict:
    """XLA's memory analysis of the vmapped chunk for `seeds` runs (compiled, not run)."""
    from ddpg_jax.host.driver import stack_hparams

    keys = jnp.stack([jax.random.key(s) for s in range(seeds)])
    hps = stack_hparams([hp] * seeds)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, hps)
    compiled = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0).lower(abstract, hps).compile()
    m = compiled.memory_analysis()
    sizes = {
        "argument_bytes": int(m.argument_size_in_bytes),
        "output_bytes": int(m.output_size_in_bytes),
        "alias_bytes": int(m.alias_size_in_bytes),
        "temp_bytes": int(m.temp_size_in_bytes),
        "code_bytes": int(m.generated_code_size_in_bytes),
    }
    sizes["peak_bytes"] = (
        sizes["argument_bytes"] + sizes["temp_bytes"] + sizes["output_bytes"] - sizes["alias_bytes"]
    )
    return sizes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--task", default="cheetah_run")
    p.add_argument("--preset", default="fast")
    p.add_argument("--algo", default="ddpg")
    p.add_argument("--capacity", type=int, default=1_000_000, help="replay transitions per seed")
    p.add_argument("--set", default="", help="comma list of KEY=VALUE overrides")
    p.add_argument("--analysis-seeds", default="1,8", help="seed counts whose compiled chunk is analysed")
    p.add_argument("--no-compile", action="store_true", help="carry bytes only, no compiled analysis")
    args = p.parse_args(argv)
    configure_xla()  # the flags `ddpg-jax` runs with, before JAX's first computation

    from ddpg_jax.config import validate
    from ddpg_jax.host import memory as sweep
    from ddpg_jax.host.driver import make_env
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset
    from ddpg_jax.replay import bytes_per_transition, make_replay
    from ddpg_jax.train import make_train

    sets = [f"replay_capacity={args.capacity}"] + [kv for kv in args.set.split(",") if kv]
    if args.tiny:
        if args.task == p.get_default("task"):
            args.task = "pendulum_swingup"  # the cheapest MJX compile on a CPU
        sets += [
            "replay_capacity=4096",
            "num_envs=4",
            "batch_size=32",
            "warmup_steps=64",
            "eval_every=128",
            "eval_episodes=2",
            "episode_length=50",
            "actor_hidden=32,32",
            "critic_hidden=32,32",
            "updates_per_step=1",
        ]
        if args.analysis_seeds == p.get_default("analysis_seeds"):
            args.analysis_seeds = "1,2"
    cfg, hp = make_preset(args.preset, args.task, args.algo)
    cfg, hp = apply_overrides(cfg, hp, sets)
    validate(cfg, hp)
    env = make_env(cfg)
    obs_dim, act_dim = env.spec.obs_dim, env.spec.act_dim
    episode_length = cfg.episode_length or env.spec.episode_length

    stats = jax.devices()[0].memory_stats() or {}
    meta = {
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "task": args.task,
        "config": {
            k: v
            for k, v in cfg.to_dict().items()
            if k in ("algo", "num_envs", "batch_size", "replay_capacity", "updates_per_step", "norm")
        },
        "memory_stats": {k: int(v) for k, v in stats.items() if isinstance(v, int | float)},
    }
    emit = Rows(args.json, meta).emit

    # Replay: its arrays' actual sizes -------------------------------------------------------------
    replay = make_replay(cfg.replay_capacity, cfg.num_envs, obs_dim, act_dim, cfg.batch_size, episode_length)
    arrays = jax.eval_shape(replay.init)
    replay_bytes = tree_bytes(arrays)
    stored = arrays.obs.shape[0] * arrays.obs.shape[1]  # rows × envs (capacity rounded to envs)
    per_transition = replay_bytes / stored
    naive = (2 * obs_dim + act_dim + 2) * F32
    issue = (obs_dim + act_dim + 2) * F32
    emit(
        {
            "figure": "memory",
            "row": "replay",
            "task": args.task,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "episode_length": episode_length,
            "capacity": stored,
            "replay_bytes": replay_bytes,
            "bytes_per_transition": per_transition,
            "formula_bytes_per_transition": bytes_per_transition(obs_dim, act_dim, episode_length),
            "naive_bytes_per_transition": naive,
            "issue_bytes_per_transition": issue,
            "ratio_to_naive": per_transition / naive,
            "ratio_to_issue": per_transition / issue,
            "leaves": {name: tree_bytes(leaf) for name, leaf in arrays._asdict().items()},
        }
    )

    # One run's carry ------------------------------------------------------------------------------
    trainer = make_train(cfg, env)
    hp = hp.as_arrays()
    carry = jax.eval_shape(trainer.init, jax.random.key(0), hp)
    parts = {name: tree_bytes(leaf) for name, leaf in carry._asdict().items()}
    carry_bytes = sum(parts.values())
    emit({"figure": "memory", "row": "carry", "task": args.task, "carry_bytes": carry_bytes, "parts": parts})

    # Compiled programs for R seeds ----------------------------------------------------------------
    programs = []
    if not args.no_compile:
        for seeds in sorted({int(s) for s in args.analysis_seeds.split(",") if s}):
            sizes = program_memory(trainer, hp, seeds)
            programs.append((seeds, sizes["peak_bytes"]))
            emit({"figure": "memory", "row": "program", "task": args.task, "seeds": seeds, **sizes})

    # Seeds that fit -------------------------------------------------------------------------------
    if len(programs) >= 2:
        (r1, b1), (r2, b2) = programs[0], programs[-1]
        per_seed = (b2 - b1) / (r2 - r1)
        fixed = b1 - r1 * per_seed
        basis = f"compiled chunk, fitted through R={r1} and R={r2}"
    elif programs:
        (r1, b1) = programs[0]
        per_seed, fixed, basis = b1 / r1, 0.0, f"compiled chunk at R={r1}, all of it per seed"
    else:
        per_seed, fixed, basis = float(carry_bytes), 0.0, "carry only (--no-compile)"

    def fit(available: float) -> int:
        return max(0, math.floor((available - fixed) / per_seed))

    nominal = NOMINAL_CARD_GIB * 2**30
    sweep_per_run = sweep.bytes_per_run(cfg, obs_dim, act_dim, episode_length)
    row = {
        "figure": "memory",
        "row": "seeds",
        "task": args.task,
        "basis": basis,
        "per_seed_bytes": per_seed,
        "fixed_bytes": fixed,
        "replay_share_of_seed": replay_bytes / per_seed,
        "max_seeds_nominal_80gib": fit(nominal),
        "sweep_bytes_per_run": sweep_per_run,
        "sweep_estimate_ratio": sweep_per_run / per_seed,
        "sweep_max_seeds_nominal_80gib": int(nominal // sweep_per_run),
    }
    if "bytes_limit" in stats:
        row["bytes_limit"] = int(stats["bytes_limit"])
        row["max_seeds_bytes_limit"] = fit(stats["bytes_limit"])
        available = sweep.available_bytes(None)  # what `ddpg-jax sweep` would plan with, now
        row["sweep_available_bytes"] = available
        row["sweep_max_seeds"] = int(available // sweep_per_run)
    emit(row)
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
