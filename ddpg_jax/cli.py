"""`ddpg-jax` command line (tyro). Exit codes: 0 done, 2 bad input, 3 non-finite values, 1 otherwise."""

from __future__ import annotations

import dataclasses
import sys
from typing import Annotated, Literal

import tyro

from ddpg_jax import xla_flags
from ddpg_jax.config import ConfigError


@dataclasses.dataclass
class Train:
    """Train one agent on one task and write a run directory."""

    env: str = "cartpole_swingup"
    """Task id (see `ddpg-jax envs`)."""
    algo: Literal["ddpg", "td3", "naf"] = "ddpg"
    """Agent."""
    preset: Literal["paper", "fast", "td3"] = "fast"
    """Recipe: paper (Lillicrap et al. 2015 exactly), fast (tuned for GPU wall-clock), td3."""
    seed: int = 0
    """PRNG seed; the same seed gives the same run."""
    total_steps: int | None = None
    """Environment steps (default: the preset's)."""
    num_envs: int | None = None
    """Parallel environments (default: the preset's)."""
    out: str = "runs/latest"
    """Run directory."""
    set: Annotated[list[str], tyro.conf.UseAppendAction] = dataclasses.field(default_factory=list)
    """Override a Config or HParams field: --set KEY=VALUE (repeatable)."""
    overwrite: bool = False
    """Replace an existing run directory."""
    no_progress: bool = False
    """Hide the progress bar."""
    deterministic: bool = False
    """GPU: make XLA's reductions deterministic (--xla_gpu_deterministic_ops); slower. CPU is always."""
    model_based: bool = False
    """NAF with model-based acceleration (Gu et al. 2016, Alg. 2): imagination rollouts on a fitted
    TVLG or a global NN (model=nn); options via --set (model, imagination_steps, tvlg_prior,
    ilqg_exploration, mb_policy_prob, nn_width, nn_updates, ...)."""


@dataclasses.dataclass
class Envs:
    """List the registered tasks with observation/action sizes, episode length and control dt."""

    load: bool = False
    """Load every task to print its sizes (slow); by default only the names are listed."""


def _config_from(args: Train):
    """(Config, HParams, model-based options or None) from the preset and the overrides."""
    from ddpg_jax.config import apply_overrides, make_preset

    cfg, hp = make_preset(args.preset, args.env, args.algo)
    sets = list(args.set)
    if args.total_steps is not None:
        sets.append(f"total_steps={args.total_steps}")
    if args.num_envs is not None:
        sets.append(f"num_envs={args.num_envs}")
    mb = None
    if args.model_based:
        from ddpg_jax.imagination import MBConfig, apply_mb_overrides

        mbcfg, sets = apply_mb_overrides(MBConfig(), sets)
        mb = mbcfg.to_dict()
    cfg, hp = apply_overrides(cfg, hp, sets)
    return cfg, hp, mb


def set_deterministic() -> None:
    """Ask XLA for deterministic GPU kernels; must run before JAX initialises its backend."""
    xla_flags.add(xla_flags.GPU_DETERMINISTIC)


def cmd_train(args: Train) -> int:
    from ddpg_jax.run import train_run

    if args.deterministic:
        set_deterministic()
    cfg, hp, mb = _config_from(args)
    result = train_run(
        cfg, hp, seed=args.seed, out=args.out, overwrite=args.overwrite, progress=not args.no_progress, mb=mb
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


def cmd_envs(args: Envs) -> int:
    import envs

    for name in envs.names():
        if args.load or not name.startswith(("playground/", "brax/")):
            try:
                print(envs.make(name).describe())
            except ValueError as err:
                print(f"{name:28s} unavailable: {err}")
        else:
            print(name)
    return 0


def _commands() -> dict:
    from ddpg_jax.evaluate import EvalArgs, cmd_eval
    from ddpg_jax.planner import PlanArgs, cmd_plan
    from ddpg_jax.report import ReportArgs, cmd_report
    from ddpg_jax.score import ScoreArgs, cmd_score
    from ddpg_jax.sweep import ResumeArgs, SweepArgs, cmd_resume, cmd_sweep

    return {
        "train": (Train, cmd_train),
        "sweep": (SweepArgs, cmd_sweep),
        "resume": (ResumeArgs, cmd_resume),
        "eval": (EvalArgs, cmd_eval),
        "envs": (Envs, cmd_envs),
        "plan": (PlanArgs, cmd_plan),
        "score": (ScoreArgs, cmd_score),
        "report": (ReportArgs, cmd_report),
    }


COMMANDS = _commands()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    xla_flags.configure()  # before JAX's first computation: CPU runs bitwise for any vmap width
    parsers = {name: cls for name, (cls, _) in COMMANDS.items()}
    args = tyro.extras.subcommand_cli_from_dict(parsers, args=argv, prog="ddpg-jax")
    handler = next(fn for cls, fn in COMMANDS.values() if isinstance(args, cls))
    try:
        return handler(args)
    except ConfigError as err:
        print(f"ddpg-jax: error: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - map the run's own failure modes to exit codes
        from ddpg_jax.run import NonFiniteError

        if isinstance(err, NonFiniteError):
            print(f"ddpg-jax: stopped: {err}", file=sys.stderr)
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())
