"""`train`, `sweep` and `resume`: the commands that run the training loop (`ddpg_jax.host.driver`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ddpg_jax.config import CONFIG_KEYS, HPARAM_KEYS, MB_KEYS, MBConfig
from ddpg_jax.host import distributed, sweep, video
from ddpg_jax.host.driver import train_run
from ddpg_jax.host.overrides import TOP_LEVEL, apply_sets
from ddpg_jax.host.presets import make_preset

Repeated = Annotated[list[str], tyro.conf.UseAppendAction]
SET_HELP = (
    "Override a field for the run(s): --set KEY=VALUE (repeatable). Static Config keys (each change "
    f"recompiles): {', '.join(k for k in CONFIG_KEYS if k not in TOP_LEVEL)}. Traced HParams keys: "
    f"{', '.join(HPARAM_KEYS)}. With --model-based, MBConfig keys: {', '.join(MB_KEYS)}."
)

# Training ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class Recipe:
    """What `train` and `sweep` share: the task, the agent, the recipe and its overrides."""

    env: str = "cartpole_swingup"
    """Task id (see `ddpg-jax envs`)."""
    algo: Literal["ddpg", "td3", "naf"] = "ddpg"
    """Agent."""
    preset: Literal["paper", "fast", "td3"] = "fast"
    """Recipe: paper (Lillicrap et al. 2015 exactly), fast (tuned for GPU wall-clock), td3."""
    set: Annotated[list[str], tyro.conf.UseAppendAction, tyro.conf.arg(help=SET_HELP)] = dataclasses.field(
        default_factory=list
    )
    total_steps: int | None = None
    """Environment steps per run (default: the preset's)."""
    overwrite: bool = False
    """Replace an existing run or sweep directory."""
    no_progress: bool = False
    """Hide the progress bar."""
    deterministic: bool = False
    """GPU: make XLA's reductions deterministic (--xla_gpu_deterministic_ops); slower. CPU is always."""
    no_program_cache: bool = False
    """Compile every program instead of loading it from the program cache ($DDPG_JAX_CACHE/programs)."""
    model_based: bool = False
    """NAF with model-based acceleration (Gu et al. 2016, Alg. 2): imagination rollouts on a fitted
    TVLG or a global NN (model=nn); its options (`config.MBConfig`: model, imagination_steps,
    tvlg_prior, ilqg_exploration, nn_width, …) go in --set, and in --grid as static keys."""


@dataclasses.dataclass
class Train(Recipe):
    """Train one agent on one task and write a run directory."""

    seed: int = 0
    """PRNG seed; the same seed gives the same run."""
    num_envs: int | None = None
    """Parallel environments (default: the preset's)."""
    out: str = "runs/latest"
    """Run directory."""
    video: bool = False
    """At the end, write OUT/video.mp4: one episode of the greedy policy (`ddpg-jax video`)."""


def cmd_train(args: Train) -> int:
    cfg, hp = make_preset(args.preset, args.env, args.algo)
    sets = list(args.set)
    if args.total_steps is not None:
        sets.append(f"total_steps={args.total_steps}")
    if args.num_envs is not None:
        sets.append(f"num_envs={args.num_envs}")
    cfg, hp, mb = apply_sets(cfg, hp, MBConfig() if args.model_based else None, sets)
    result = train_run(
        cfg,
        hp,
        seed=args.seed,
        out=args.out,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        mb=mb,
        program_cache=not args.no_program_cache,
    )
    s = result.summary
    print(
        f"final eval return {s['final_eval_return']:.1f} (best {s['best_eval_return']:.1f}) after "
        f"{s['env_steps']} env steps; train {s['train_seconds']:.1f} s, compile {s['compile_seconds']:.1f} s"
    )
    if args.video:
        print(video.describe(video.make_video(args.out, Path(args.out) / "video.mp4")))
    print(
        f"run directory: {args.out}  (summary.json, metrics.jsonl, plots/learning_curve.png, "
        f"plots/q_vs_return.png, checkpoints/, tb/{', video.mp4' if args.video else ''})"
    )
    return 0


@dataclasses.dataclass
class SweepArgs(Recipe):
    """Run seeds × a hyperparameter grid as vmapped compiled programs."""

    seeds: int = 4
    """Seeds 0 … N-1 for every grid point."""
    grid: Repeated = dataclasses.field(default_factory=list)
    """A swept key: --grid KEY=V1,V2,… (repeatable; traced keys share one compile)."""
    out: str = "runs/sweep"
    """Sweep directory."""
    memory_limit_gb: float | None = None
    """Device memory the sweep may use (default: what the device reports, or 70% of free RAM)."""
    cluster: tyro.conf.OmitArgPrefixes[distributed.ClusterArgs] = dataclasses.field(
        default_factory=distributed.ClusterArgs
    )
    """Several processes (machines): every one runs the same command with its --process-id."""


def cmd_sweep(args: SweepArgs) -> int:
    distributed.initialize(args.cluster, args.out, dataclasses.asdict(args))  # before JAX computes
    sets = list(args.set) + ([f"total_steps={args.total_steps}"] if args.total_steps is not None else [])
    result = sweep.run_sweep(
        env=args.env,
        algo=args.algo,
        preset=args.preset,
        seeds=args.seeds,
        out=args.out,
        grid=list(args.grid),
        sets=sets,
        model_based=args.model_based,
        overwrite=args.overwrite,
        memory_limit_gb=args.memory_limit_gb,
        progress=not args.no_progress,
        program_cache=not args.no_program_cache,
        record=dataclasses.asdict(args),
    )
    print(f"{result['runs']} runs in {result['groups']} compiled group(s); sweep directory: {result['dir']}")
    for entry in result["index"] if distributed.is_main() else []:
        s = entry["summary"]
        print(
            f"  {entry['label']:40s} seed {entry['seed']:3d}  final {s['final_eval_return']:8.1f}  "
            f"best {s['best_eval_return']:8.1f}"
        )
    return 0


@dataclasses.dataclass
class ResumeArgs:
    """Continue a run or a sweep from its last checkpoint."""

    dir: tyro.conf.Positional[str]
    """Run or sweep directory."""
    total_steps: int | None = None
    """Train each run to this many env steps (default: the recorded total)."""
    no_progress: bool = False
    """Hide the progress bar."""
    no_program_cache: bool = False
    """Compile every program instead of loading it from the program cache."""
    cluster: tyro.conf.OmitArgPrefixes[distributed.ClusterArgs] = dataclasses.field(
        default_factory=distributed.ClusterArgs
    )
    """A sweep of several processes: the flags it was started with."""


def cmd_resume(args: ResumeArgs) -> int:
    distributed.initialize(args.cluster, args.dir, dataclasses.asdict(args))
    result = sweep.resume(
        args.dir,
        total_steps=args.total_steps,
        progress=not args.no_progress,
        program_cache=not args.no_program_cache,
    )
    if result["sweep"]:
        print(f"resumed sweep {args.dir} ({len(result['summaries'])} runs)")
    else:
        s = result["summaries"][0]
        print(
            f"final eval return {s['final_eval_return']:.1f} after {s['env_steps']} env steps; "
            f"run directory {args.dir}"
        )
    return 0
