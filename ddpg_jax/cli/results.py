"""The commands that read what training wrote, or prepare it: eval, plan, score, report, export,
video, cache and envs (the work is in `ddpg_jax.host`)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Literal

import tyro

import envs
from ddpg_jax.cli.training import Repeated
from ddpg_jax.config import ConfigError
from ddpg_jax.host import evaluate, planner, plots, policy, program_cache, report, score, task, video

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
    video: bool = False
    """Also write DIR/video.mp4: the first of these episodes, rendered at 256×256 (`ddpg-jax video`)."""


def cmd_eval(args: EvalArgs) -> int:
    if args.video:
        video.renderable(args.dir)  # a task that cannot be drawn is refused before anything compiles
    result = evaluate.evaluate_run(args.dir, args.episodes, args.seed, record=args.video)
    mean, std, n = result["mean"], result["std"], result["episodes"]
    print(
        f"checkpoint at env step {result['checkpoint_step']}: return {mean:.1f} ± {std:.1f} over {n} episodes"
    )
    print(json.dumps({k: v for k, v in result.items() if k not in ("returns", "physics")}))
    if args.video:
        print(video.describe(video.make_video(args.dir, Path(args.dir) / "video.mp4", evaluation=result)))
    return 0


@dataclasses.dataclass
class VideoArgs:
    """Render the greedy policy of a run's last checkpoint (pixel run or not) as MP4 or GIF."""

    dir: tyro.conf.Positional[str]
    """Run directory (of `train`, or one run of a sweep)."""
    out: str = "video.mp4"
    """The video file: .mp4 (H.264, through the ffmpeg imageio-ffmpeg ships) or .gif."""
    episodes: int = 1
    """Episodes, one after the other."""
    size: int = 256
    """Height and width of the frames."""
    seed: int = 0
    """Seed of the episodes' initial states: with `eval`'s seed (12345) and --episodes, eval's episodes."""


def cmd_video(args: VideoArgs) -> int:
    info = video.make_video(args.dir, args.out, episodes=args.episodes, size=args.size, seed=args.seed)
    print(video.describe(info))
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
    plots: str | None = None
    """Also write scores_<task>.png here: normalised return against env steps, one line per config
    (the paper's Figure 2; a sweep over target_network × norm=batch,none is its ablation), and
    q_vs_return_<task>.png: each config's Q estimates against observed returns, seeds pooled (Figure 3)."""
    n_boot: int = 2000
    """Bootstrap resamples for the 95% interval of R_av."""


def cmd_score(args: ScoreArgs) -> int:
    if args.n_boot < 0:
        raise ConfigError("--n-boot must be >= 0")
    anchors = score.load_anchors([score.DEFAULT_ANCHORS, *args.anchors])
    runs = score.find_runs(args.dirs)
    result = score.score_runs(runs, anchors, allow_partial=args.allow_partial_anchors, n_boot=args.n_boot)
    print(json.dumps(result, indent=2, sort_keys=True) if args.json else score.format_table(result))
    if args.plots is not None:
        written = plots.plot_scores(score.curves(runs, anchors), args.plots)
        written += plots.plot_q_returns(score.q_returns(runs), args.plots)
        print(f"wrote {len(written)} plot(s) under {args.plots}", file=sys.stderr)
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
    threshold: Repeated = dataclasses.field(default_factory=list)
    """R or TASK=R (repeatable): also the env steps and seconds to the first evaluation ≥ R, per seed,
    and whether the run stays there (median of the later evaluations ≥ 0.9 R)."""


def parse_thresholds(items: list[str]) -> dict[str, float]:
    """["800", "cheetah_run=600"] -> {"*": 800.0, "cheetah_run": 600.0}; bad input is a ConfigError."""
    out = {}
    for item in items:
        task, _, value = item.rpartition("=")
        try:
            out[task or "*"] = float(value)
        except ValueError:
            raise ConfigError(f"--threshold {item!r}: expected R or TASK=R with R a number") from None
    return out


def cmd_report(args: ReportArgs) -> int:
    if args.n_boot < 0:
        raise ConfigError("--n-boot must be >= 0")
    thresholds = parse_thresholds(args.threshold)
    try:
        result, markdown = report.make_report(
            args.dir,
            args.out,
            n_boot=args.n_boot,
            seed=args.seed,
            plots=not args.no_plots,
            thresholds=thresholds,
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
    """List the registered tasks (names only, no model loaded; the list is kept in the program
    cache, so a later listing imports no simulator); --load adds each task's observation/action
    sizes, episode length and control dt."""

    load: bool = False
    """Load every task to print its sizes (slow: it builds each MJX model)."""


def cmd_envs(args: Envs) -> int:
    for name in envs.names() if args.load else task.names(program_cache.ProgramCache()):
        if not args.load:
            alias = f"  (playground/{envs.SHORT_IDS[name]})" if name in envs.SHORT_IDS else ""
            print(f"{name}{alias}")
            continue
        try:
            print(envs.make(name).describe())
        except ValueError as err:
            print(f"{name:28s} unavailable: {err}")
    return 0
