"""Sweeps: seeds × a grid of hyperparameters as vmapped compiled programs, and `resume`.

Grid keys that are traced (`HParams`: learning rates, τ, γ, noise, weight decay, …) and the seeds
become one run axis of one compiled program. Keys of the static `Config` (shapes, loop lengths,
program switches) change the program: each of their combinations is a separate compile, run one
after another, each still vmapped over its seeds and traced values.

Before compiling, the memory one run needs (the replay buffer dominates) is estimated and the run
axis is split into sequential groups that fit, or the sweep is refused with a one-line message.
With several devices the run axis is sharded over them (see `run.drive`).

Sweep directory:
    sweep.json                 what was asked and how it was grouped (enough to resume)
    index.json                 one entry per (config, seed): label, seed, run directory, summary
    runs/<label>/seed_<k>/     a run record in the same format as `ddpg-jax train` writes
    groups/<g>/checkpoints/    the vmapped carry of group g
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import jax
import tyro

from ddpg_jax.checkpoint import has_checkpoint, write_json
from ddpg_jax.config import (
    CONFIG_KEYS,
    HPARAM_KEYS,
    Config,
    ConfigError,
    HParams,
    _parse_value,
    apply_overrides,
    make_preset,
    validate,
)


@dataclasses.dataclass
class SweepArgs:
    """Run seeds × a hyperparameter grid as vmapped compiled programs."""

    env: str = "cartpole_swingup"
    """Task id (see `ddpg-jax envs`)."""
    algo: Literal["ddpg", "td3", "naf"] = "ddpg"
    """Agent."""
    preset: Literal["paper", "fast", "td3"] = "fast"
    """Recipe the sweep starts from."""
    seeds: int = 4
    """Seeds 0 … N-1 for every grid point."""
    grid: Annotated[list[str], tyro.conf.UseAppendAction] = dataclasses.field(default_factory=list)
    """A swept key: --grid KEY=V1,V2,… (repeatable; traced keys share one compile)."""
    set: Annotated[list[str], tyro.conf.UseAppendAction] = dataclasses.field(default_factory=list)
    """Override a Config or HParams field for every run: --set KEY=VALUE (repeatable)."""
    total_steps: int | None = None
    """Environment steps per run (default: the preset's)."""
    out: str = "runs/sweep"
    """Sweep directory."""
    overwrite: bool = False
    """Replace an existing sweep directory."""
    memory_limit_gb: float | None = None
    """Device memory the sweep may use (default: what the device reports, or 70% of free RAM)."""
    no_progress: bool = False
    """Hide the progress bar."""
    deterministic: bool = False
    """GPU: deterministic XLA reductions (--xla_gpu_deterministic_ops); slower."""
    model_based: bool = False
    """NAF with model-based acceleration (`imagination.MBConfig`): its keys go in --set, and in --grid
    as static keys (each value its own compile)."""


@dataclasses.dataclass
class ResumeArgs:
    """Continue a run or a sweep from its last checkpoint."""

    dir: tyro.conf.Positional[str]
    """Run or sweep directory."""
    total_steps: int | None = None
    """Train each run to this many env steps (default: the recorded total)."""
    no_progress: bool = False
    """Hide the progress bar."""


# Planning ------------------------------------------------------------------------------------------


def parse_grid(
    items: list[str], cfg: Config, mbcfg: Any = None
) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
    """Split `KEY=V1,V2` items into (static values, traced HParams values), type-checked.

    Static keys are `Config` fields and, when `mbcfg` (an `imagination.MBConfig`) is given, its fields.
    """
    mb_keys = tuple(f.name for f in dataclasses.fields(mbcfg)) if mbcfg is not None else ()
    static: dict[str, list[Any]] = {}
    traced: dict[str, list[Any]] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid expects KEY=V1,V2,..., got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip().replace("-", "_")
        # a tuple-valued key (hidden widths) takes "64x64" per grid value, so split on commas only otherwise
        values = (
            [v for v in text.split(",") if v]
            if key not in ("actor_hidden", "critic_hidden")
            else text.split(";")
        )
        if not values:
            raise ConfigError(f"--grid {key}= has no values")
        if key in HPARAM_KEYS:
            traced[key] = [_parse_value(key, v, 0.0) for v in values]
        elif key in CONFIG_KEYS:
            static[key] = [_parse_value(key, v, getattr(cfg, key)) for v in values]
        elif key in mb_keys:
            static[key] = [_parse_value(key, v, getattr(mbcfg, key)) for v in values]
        else:
            allowed = ", ".join(sorted(CONFIG_KEYS + HPARAM_KEYS + mb_keys))
            raise ConfigError(f"unknown grid key {key!r}; allowed: {allowed}")
    return static, traced


def combos(values: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(values)
    return [dict(zip(keys, vs, strict=True)) for vs in itertools.product(*(values[k] for k in keys))]


def label_of(point: dict[str, Any]) -> str:
    if not point:
        return "base"
    return "_".join(
        f"{k}={v if not isinstance(v, tuple) else 'x'.join(map(str, v))}" for k, v in point.items()
    )


def bytes_per_run(cfg: Config, obs_dim: int, act_dim: int, episode_length: int) -> int:
    """Device bytes one run's carry needs: replay (dominant) + networks, targets, Adam moments, envs."""
    from ddpg_jax.replay import bytes_per_transition

    replay = bytes_per_transition(obs_dim, act_dim, episode_length) * cfg.replay_capacity
    widths = [obs_dim, *cfg.actor_hidden, act_dim]
    actor = sum((a + 1) * b for a, b in itertools.pairwise(widths))
    cwidths = [obs_dim, cfg.critic_hidden[0], cfg.critic_hidden[0] + act_dim, *cfg.critic_hidden[1:], 1]
    critic = sum((a + 1) * b for a, b in itertools.pairwise(cwidths)) * (2 if cfg.twin_critics else 1)
    params = 4 * (actor + critic) * 4  # online, target, two Adam moments; float32
    # Activations of one update (batch × widest layer, a few copies) and the env states.
    work = 4 * cfg.batch_size * max(widths + cwidths) * 16 + 4 * cfg.num_envs * 4096
    return int(replay + params + work)


def carry_bytes(trainer: Any, hp: HParams) -> int:
    """Bytes of one run's carry (`trainer.init`'s output), from its abstract shapes; traces, never runs."""
    abstract = jax.eval_shape(trainer.init, jax.random.key(0), hp)
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(abstract) if hasattr(x, "dtype")))


def available_bytes(limit_gb: float | None) -> int:
    if limit_gb is not None:
        return int(limit_gb * 2**30)
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(0.9 * (stats["bytes_limit"] - stats.get("bytes_in_use", 0)))
    return int(0.7 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def group_sizes(num_runs: int, per_run: int, available: int, devices: int, per_device: int = 1) -> list[int]:
    """Split `num_runs` into sequential groups that fit in `available` bytes, sizes a multiple of `devices`.

    Groups are padded to equal width (one compile serves them all), and a program holds at least
    `per_device` runs per device (`run.min_runs_per_device()`: 2 on CPU). Raises ConfigError if that
    smallest program does not fit.
    """
    fit = available // max(per_run, 1)
    fit -= fit % devices
    if fit < devices * per_device:
        gib = per_run / 2**30
        raise ConfigError(
            f"{per_device} run(s) per device need ~{per_device * gib:.2f} GiB per device but only "
            f"{available / 2**30:.2f} GiB is available (for {devices} device(s)); "
            "lower replay_capacity or num_envs"
        )
    groups = math.ceil(num_runs / fit)
    width = math.ceil(num_runs / groups)
    width += -width % devices
    sizes = []
    left = num_runs
    while left > 0:
        sizes.append(min(width, left))
        left -= width
    return sizes


# Running -------------------------------------------------------------------------------------------


def _split_static(point: dict[str, Any], mbcfg: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(Config fields, MBConfig fields) of a static grid point."""
    mb_keys = {f.name for f in dataclasses.fields(mbcfg)} if mbcfg is not None else set()
    return {k: v for k, v in point.items() if k not in mb_keys}, {
        k: v for k, v in point.items() if k in mb_keys
    }


def run_sweep(args: SweepArgs) -> dict[str, Any]:
    from ddpg_jax.run import (
        RunSpec,
        build_trainer,
        drive,
        make_env,
        min_runs_per_device,
        prepare_dir,
        write_run_config,
    )

    if args.seeds < 1:
        raise ConfigError(f"--seeds={args.seeds}; must be >= 1")
    base_cfg, base_hp = make_preset(args.preset, args.env, args.algo)
    sets = list(args.set) + ([f"total_steps={args.total_steps}"] if args.total_steps is not None else [])
    base_mb = None
    if args.model_based:
        from ddpg_jax.imagination import MBConfig, apply_mb_overrides

        base_mb, sets = apply_mb_overrides(MBConfig(), sets)
    base_cfg, base_hp = apply_overrides(base_cfg, base_hp, sets)
    static, traced = parse_grid(args.grid, base_cfg, base_mb)
    if base_mb is None and any(k.startswith("mb_") for k in traced):
        raise ConfigError(f"grid keys {sorted(k for k in traced if k.startswith('mb_'))} need --model-based")
    plan = []
    for s_point in combos(static):
        cfg_point, mb_point = _split_static(s_point, base_mb)
        cfg = dataclasses.replace(base_cfg, **cfg_point)
        mb = dataclasses.replace(base_mb, **mb_point).to_dict() if base_mb is not None else None
        points = []
        for t_point in combos(traced):
            hp = base_hp._replace(**t_point)
            validate(cfg, hp)
            points.append((t_point, hp))
        plan.append((s_point, cfg, mb, points))
    # Every program is built (and so validated) before the directory is touched or anything compiles.
    built = []
    for s_point, cfg, mb, points in plan:
        env = make_env(cfg)
        built.append((s_point, cfg, mb, points, env, build_trainer(cfg, env, mb)))
    out = prepare_dir(args.out, overwrite=args.overwrite)
    record = {"args": dataclasses.asdict(args), "groups": []}
    index = []
    for s_point, cfg, mb, points, env, trainer in built:
        runs = []
        for t_point, hp in points:
            label = label_of({**s_point, **t_point})
            for seed in range(args.seeds):
                spec = RunSpec(seed=seed, hp=hp, out=out / "runs" / label / f"seed_{seed}")
                spec.out.mkdir(parents=True)
                extra = {"sweep": {"label": label, "point": {**s_point, **t_point}}, "model_based": mb}
                write_run_config(spec, cfg, extra)
                runs.append(spec)
        episode_length = cfg.episode_length or env.spec.episode_length
        per_run = bytes_per_run(cfg, env.spec.obs_dim, env.spec.act_dim, episode_length)
        if mb is not None:  # B, B_old, the model, R_f and the NN's data ring on top of the plain carry
            hp0 = points[0][1]
            per_run += carry_bytes(trainer, hp0) - carry_bytes(build_trainer(cfg, env), hp0)
        devices = len(jax.devices())
        available = available_bytes(args.memory_limit_gb)
        sizes = group_sizes(len(runs), per_run, available, devices, min_runs_per_device())
        width = max(sizes)
        start = 0
        for size in sizes:
            gid = f"g{len(record['groups'])}"
            members = runs[start : start + size]
            start += size
            record["groups"].append(
                {
                    "id": gid,
                    "static": s_point,
                    "config": cfg.to_dict(),
                    "width": width,
                    "runs": [str(r.out.relative_to(out)) for r in members],
                }
            )
            write_json(out / "sweep.json", record)
            summaries, _ = drive(
                cfg,
                env,
                members,
                out / "groups" / gid,
                progress=not args.no_progress,
                pad_to=width,
                trainer=trainer,
            )
            for r, s in zip(members, summaries, strict=True):
                index.append(
                    {
                        "label": r.out.parent.name,
                        "seed": r.seed,
                        "dir": str(r.out.relative_to(out)),
                        "summary": s,
                    }
                )
            write_json(out / "index.json", index)
    return {"dir": str(out), "runs": len(index), "groups": len(record["groups"]), "index": index}


def cmd_sweep(args: SweepArgs) -> int:
    if args.deterministic:
        from ddpg_jax.cli import set_deterministic

        set_deterministic()
    result = run_sweep(args)
    print(f"{result['runs']} runs in {result['groups']} compiled group(s); sweep directory: {result['dir']}")
    for entry in result["index"]:
        s = entry["summary"]
        print(
            f"  {entry['label']:40s} seed {entry['seed']:3d}  final {s['final_eval_return']:8.1f}  "
            f"best {s['best_eval_return']:8.1f}"
        )
    return 0


def load_run_config(run_dir: Path) -> tuple[Config, HParams, int]:
    record = json.loads((run_dir / "config.json").read_text())
    cfg_dict = dict(record["config"])
    for k in ("actor_hidden", "critic_hidden"):
        cfg_dict[k] = tuple(cfg_dict[k])
    return Config(**cfg_dict), HParams(**record["hparams"]), int(record["seed"])


def load_model_based(run_dir: Path) -> dict | None:
    """The run's model-based options (`imagination.MBConfig` as a dict), or None for a plain run."""
    return json.loads((run_dir / "config.json").read_text()).get("model_based")


def _extend(run_dir: Path, cfg: Config, total_steps: int) -> Config:
    """Record a new total in the run's config.json (the compiled program does not depend on it)."""
    if total_steps < 1:
        raise ConfigError(f"--total-steps={total_steps}; must be >= 1")
    record = json.loads((run_dir / "config.json").read_text())
    record["config"]["total_steps"] = total_steps
    write_json(run_dir / "config.json", record)
    return dataclasses.replace(cfg, total_steps=total_steps)


def cmd_resume(args: ResumeArgs) -> int:
    from ddpg_jax.run import RunSpec, build_trainer, drive, make_env, train_run

    root = Path(args.dir)
    if (root / "sweep.json").exists():
        record = json.loads((root / "sweep.json").read_text())
        for group in record["groups"]:
            runs = []
            for rel in group["runs"]:
                cfg, hp, seed = load_run_config(root / rel)
                if args.total_steps is not None:
                    cfg = _extend(root / rel, cfg, args.total_steps)
                runs.append(RunSpec(seed=seed, hp=hp, out=root / rel))
            gdir = root / "groups" / group["id"]
            if not has_checkpoint(gdir):
                raise ConfigError(f"{gdir} holds no checkpoint to resume from")
            validate(cfg, runs[0].hp)
            env = make_env(cfg)
            drive(
                cfg,
                env,
                runs,
                gdir,
                resume=True,
                progress=not args.no_progress,
                pad_to=group["width"],
                trainer=build_trainer(cfg, env, load_model_based(root / group["runs"][0])),
            )
        print(f"resumed sweep {root}")
        return 0
    if not (root / "config.json").exists():
        raise ConfigError(f"{root} is neither a run nor a sweep directory (no config.json / sweep.json)")
    if not has_checkpoint(root):
        raise ConfigError(f"{root} holds no checkpoint to resume from")
    cfg, hp, seed = load_run_config(root)
    if args.total_steps is not None:
        cfg = _extend(root, cfg, args.total_steps)
    result = train_run(
        cfg, hp, seed=seed, out=root, resume=True, progress=not args.no_progress, mb=load_model_based(root)
    )
    s = result.summary
    print(
        f"final eval return {s['final_eval_return']:.1f} after {s['env_steps']} env steps; "
        f"run directory {root}"
    )
    return 0
