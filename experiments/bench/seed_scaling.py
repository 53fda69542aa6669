"""Seed scaling: 1, 16, 64, 256 seeds of one config vmapped into one program (the sweep path).

For each seed count R, `run.drive` trains R runs of the `fast` preset as one compiled program;
we report compile seconds, training wall seconds and aggregate env-steps/s (R × env steps / wall),
and the ratios to R = 1 measured in the same process. ``--tiny`` runs CPU-sized.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import jax

from experiments.bench.common import Rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cartpole_swingup")
    p.add_argument("--seeds", default="1,16,64,256")
    p.add_argument("--set", default="total_steps=25000", help="comma list of KEY=VALUE overrides")
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    from ddpg_jax.config import validate
    from ddpg_jax.host.driver import RunSpec, drive, make_env
    from ddpg_jax.host.overrides import apply_overrides
    from ddpg_jax.host.presets import make_preset

    cfg, hp = make_preset("fast", args.task, "ddpg")
    sets = [kv for kv in args.set.split(",") if kv]
    if args.tiny:
        sets += [
            "total_steps=384",
            "num_envs=4",
            "batch_size=32",
            "eval_every=128",
            "warmup_steps=128",
            "replay_capacity=2048",
            "eval_episodes=2",
            "episode_length=50",
            "updates_per_step=1",
        ]
    cfg, hp = apply_overrides(cfg, hp, sets)
    validate(cfg, hp)
    env = make_env(cfg)
    meta = {
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "task": args.task,
        "config": {
            k: v
            for k, v in cfg.to_dict().items()
            if k in ("num_envs", "updates_per_step", "batch_size", "total_steps", "replay_capacity")
        },
    }
    out = Rows(args.json, meta)
    rows = out.rows
    for count in (int(s) for s in args.seeds.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            runs = [RunSpec(seed=s, hp=hp, out=Path(tmp) / f"seed_{s}") for s in range(count)]
            for r in runs:
                r.out.mkdir()
            summaries, _ = drive(cfg, env, runs, Path(tmp), progress=False, plots=False)
        s = summaries[0]
        row = {
            "seeds": count,
            "compile_s": s["compile_seconds"],
            "train_s": s["train_seconds"],
            "env_steps_per_run": s["env_steps"],
            "aggregate_steps_per_s": count
            * (s["env_steps"] - cfg.warmup_iterations * cfg.num_envs)
            / s["train_seconds"],
        }
        if rows:
            row["wall_ratio_to_1"] = row["train_s"] / rows[0]["train_s"]
            row["aggregate_ratio_to_1"] = row["aggregate_steps_per_s"] / rows[0]["aggregate_steps_per_s"]
        out.emit(row)
    print(json.dumps(meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
