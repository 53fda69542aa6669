"""`ddpg-jax` command line (tyro): every command's arguments and its `cmd_*`.

Exit codes: 0 done, 2 bad input (one line on stderr, before anything compiles), 3 non-finite values
(the last good checkpoint kept), 1 otherwise. The commands are thin: the work is in `ddpg_jax.host`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

import envs
from ddpg_jax.config import CONFIG_KEYS, HPARAM_KEYS, MB_KEYS, ConfigError, MBConfig
from ddpg_jax.host import (
    distributed,
    evaluate,
    planner,
    policy,
    program_cache,
    report,
    score,
    sweep,
    xla_flags,
)
from ddpg_jax.host.driver import train_run
from ddpg_jax.host.logger import NonFiniteError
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
    print(
        f"run directory: {args.out}  (summary.json, metrics.jsonl, plots/learning_curve.png, "
        f"plots/q_vs_return.png, checkpoints/, tb/)"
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


# Evaluating and scoring --------------------------------------------------------------------------


@dataclasses.dataclass
class EvalArgs:
    """Evaluate the deterministic policy of a run's last checkpoint on fresh episodes."""

    dir: tyro.conf.Positional[str]
    """Run directory (of `train`, or one run of a sweep)."""
    episodes: int = 20
    """Evaluation episodes, run in parallel."""
    seed: int = 12345
    """Seed of the evaluation episodes' initial states."""


def cmd_eval(args: EvalArgs) -> int:
    result = evaluate.evaluate_run(args.dir, args.episodes, args.seed)
    mean, std, n = result["mean"], result["std"], result["episodes"]
    print(
        f"checkpoint at env step {result['checkpoint_step']}: return {mean:.1f} ± {std:.1f} over {n} episodes"
    )
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}))
    return 0


@dataclasses.dataclass
class PlanArgs:
    """iLQG MPC on the true model of a task, and the random policy: the normalised score's 1 and 0."""

    env: str = "pendulum_swingup"
    """Task id (see `ddpg-jax envs`)."""
    episodes: int = 16
    """Planner episodes (run together, vmapped)."""
    random_episodes: int = 100
    """Random-policy episodes."""
    out: str = "runs/anchors"
    """Directory to write anchors.json into."""
    steps: int | None = None
    """Control steps per episode (default: the task's episode length; shorter only for tests)."""
    seed: int = 0
    """PRNG seed of the initial states and random actions."""


def cmd_plan(args: PlanArgs) -> int:
    record, path = planner.write_anchors(
        args.env, args.episodes, args.random_episodes, args.out, steps=args.steps, seed=args.seed
    )
    print(planner.describe(record))
    print(f"wrote {path}")
    return 0


@dataclasses.dataclass
class ScoreArgs:
    """Normalised scores (R − R_random) / (R_iLQG − R_random) of run or sweep directories, per task."""

    dirs: tyro.conf.Positional[list[str]]
    """Run directories, or directories holding run directories at any depth (sweeps)."""
    anchors: Repeated = dataclasses.field(default_factory=list)
    """Anchors file or directory, read after the shipped ones (ddpg_jax/host/anchors/), replacing
    their tasks (repeatable)."""
    allow_partial_anchors: bool = False
    """Score runs against anchors of shorter episodes than theirs (refused by default)."""
    json: bool = False
    """Print the per-run and per-config scores as JSON instead of the table."""


def cmd_score(args: ScoreArgs) -> int:
    anchors = score.load_anchors([score.DEFAULT_ANCHORS, *args.anchors])
    result = score.score_runs(score.find_runs(args.dirs), anchors, allow_partial=args.allow_partial_anchors)
    print(json.dumps(result, indent=2, sort_keys=True) if args.json else score.format_table(result))
    return 0


@dataclasses.dataclass
class ReportArgs:
    """Summarise a run or a sweep directory: statistics over seeds with bootstrap CIs, learning curves."""

    dir: tyro.conf.Positional[str]
    """Run directory, or a sweep directory holding run directories (any depth)."""
    out: str | None = None
    """Where report.md, report.json and plots/ go (default: DIR)."""
    n_boot: int = 2000
    """Bootstrap resamples per confidence interval."""
    seed: int = 0
    """Seed of the bootstrap's numpy Generator (the report is deterministic for a given seed)."""
    no_plots: bool = False
    """Skip the learning-curve PNGs."""


def cmd_report(args: ReportArgs) -> int:
    if args.n_boot < 0:
        raise ConfigError("--n-boot must be >= 0")
    try:
        result, markdown = report.make_report(
            args.dir, args.out, n_boot=args.n_boot, seed=args.seed, plots=not args.no_plots
        )
    except ValueError as err:
        raise ConfigError(str(err)) from None
    print(markdown, end="")
    out = Path(args.out) if args.out is not None else Path(args.dir)
    print(
        f"wrote {out / 'report.md'}, {out / 'report.json'} and {len(result['plots'])} plots", file=sys.stderr
    )
    return 0


@dataclasses.dataclass
class ExportArgs:
    """Write a run's policy as a self-contained directory: policy.json, policy.npz, policy.jax."""

    dir: tyro.conf.Positional[str]
    """Run directory (of `train`, or one run of a sweep)."""
    out: str = "policy"
    """Directory to write the policy files into."""


def cmd_export(args: ExportArgs) -> int:
    info = policy.export_policy(args.dir, args.out)
    print(
        f"{info['algo']} policy of {info['env']} (checkpoint at env step {info['checkpoint_step']}, obs "
        f"{info['obs_dim']} -> action {info['act_dim']}) written to {args.out}: policy.json, policy.npz, "
        f"policy.jax ({', '.join(info['platforms'])})"
    )
    return 0


@dataclasses.dataclass
class CacheArgs:
    """The program cache and XLA's compilation cache under $DDPG_JAX_CACHE (default ~/.cache/ddpg-jax)."""

    action: tyro.conf.Positional[Literal["info", "clear"]]
    """info: entries, bytes and the last runs' hits and misses; clear: remove every entry."""


def cmd_cache(args: CacheArgs) -> int:
    root = program_cache.cache_root()
    if args.action == "clear":
        removed = program_cache.clear()
        print(f"removed {removed['files']} files ({removed['bytes'] / 2**20:.1f} MiB) under {root}")
        return 0
    info = program_cache.info()
    p, x = info["programs"], info["xla"]
    print(
        f"{root}: {p['entries']} programs ({p['bytes'] / 2**20:.1f} MiB); "
        f"XLA's cache: {x['entries']} files ({x['bytes'] / 2**20:.1f} MiB)"
    )
    for run in info["last_runs"]:
        loaded, compiled = ", ".join(run["hits"]) or "none", ", ".join(run["misses"]) or "none"
        print(f"  {run['run']}: loaded {loaded}; compiled {compiled}")
    return 0


# Tasks --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Envs:
    """List the registered tasks (names only, no model loaded); --load adds each task's
    observation/action sizes, episode length and control dt."""

    load: bool = False
    """Load every task to print its sizes (slow: it builds each MJX model)."""


def cmd_envs(args: Envs) -> int:
    for name in envs.names():
        if not args.load:
            alias = f"  (playground/{envs.SHORT_IDS[name]})" if name in envs.SHORT_IDS else ""
            print(f"{name}{alias}")
            continue
        try:
            print(envs.make(name).describe())
        except ValueError as err:
            print(f"{name:28s} unavailable: {err}")
    return 0


COMMANDS = {
    "train": (Train, cmd_train),
    "sweep": (SweepArgs, cmd_sweep),
    "resume": (ResumeArgs, cmd_resume),
    "eval": (EvalArgs, cmd_eval),
    "envs": (Envs, cmd_envs),
    "plan": (PlanArgs, cmd_plan),
    "score": (ScoreArgs, cmd_score),
    "report": (ReportArgs, cmd_report),
    "export": (ExportArgs, cmd_export),
    "cache": (CacheArgs, cmd_cache),
}


ERRORS = {
    ConfigError: (2, "error"),
    NonFiniteError: (3, "stopped"),
    distributed.DistributedError: (1, "stopped"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    xla_flags.configure()  # before JAX's first computation: CPU runs bitwise for any vmap width
    parsers = {name: cls for name, (cls, _) in COMMANDS.items()}
    args = tyro.extras.subcommand_cli_from_dict(
        parsers, args=argv, prog="ddpg-jax", config=(tyro.conf.FlagCreatePairsOff,)
    )
    handler = next(fn for cls, fn in COMMANDS.values() if isinstance(args, cls))
    if getattr(args, "deterministic", False):
        xla_flags.add(xla_flags.GPU_DETERMINISTIC)  # before the backend starts: the run has not yet
    try:
        code = distributed.call(handler, args, known=tuple(ERRORS))
    except tuple(ERRORS) as err:
        code, word = next(v for kind, v in ERRORS.items() if isinstance(err, kind))
        print(f"ddpg-jax: {word}: {err}", file=sys.stderr)
    if code and distributed.multi():
        distributed.exit_now(code)  # not the runtime's shutdown barrier: a peer may be gone
    return code


if __name__ == "__main__":
    sys.exit(main())
