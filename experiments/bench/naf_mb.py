"""Model-based NAF (issue #7; Gu et al. 2016, Fig. 3 and Table 2): episodes to within 5% of the best return.

Variants (`fast` preset with the overrides below shared by all), from three `ddpg-jax sweep`s of S
seeds per task, each one vmapped program:

  naf            plain NAF                                                        sweep "naf"
  imagination    NAF + imagination rollouts (l steps) on the TVLG model refitted  sweep "tvlg",
                 per batch of episodes (iLQG computed, never followed: p = 1)     mb_policy_prob=1
  ilqg50         ... + iLQG-guided exploration, half of the episodes follow the   mb_policy_prob=0.5
                 iLQG controller of the last refit (p = 0.5)
  ilqg100        ... + every episode follows it (p = 0)                           mb_policy_prob=0
  nn             NAF + imagination rollouts on the global NN model ("-NN")        sweep "nn"

p is a traced hyperparameter, so the three TVLG variants × S seeds are one program of 3·S runs.

The E parallel envs are the E episodes of each refit (the paper refits every 5 episodes; here every
E), so E is kept small (`--num-envs`, default 16) for the model to matter: with the 128 envs of the
`fast` preset the first refit comes after 128 episodes, when plain NAF has nearly solved the task.
I real updates per vectorised step (`--updates`, default 2: the same update-to-data ratio 1/8 as
`fast`), I·l imagined ones on top.

"Episodes" = env steps / episode length (the episodes of all parallel envs together). "Task best" =
the highest evaluation return any run of any variant reached on the task; a run's "episodes to it"
is its first evaluation ≥ 0.95 × task best (best − 0.05·|best| for negative returns; "—" when
never). `--analyse DIR` re-reads sweep directories already written; `--plot PNG` draws median
learning curves with the seeds' range. `--tiny` shrinks everything for a CPU smoke test (the test
patches in a small linear env).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.bench.naf_vs_ddpg import analyse, sweep_entries, table, within

# sweep name -> (its --set items, its --grid items)
SWEEPS: dict[str, tuple[list[str], list[str]]] = {
    "naf": ([], []),
    "tvlg": (["imagination=true", "ilqg_exploration=true"], ["mb_policy_prob=1.0,0.5,0.0"]),
    "nn": (["imagination=true", "model=nn"], []),
}
# variant -> (sweep, run label inside it)
VARIANTS: dict[str, tuple[str, str]] = {
    "naf": ("naf", "base"),
    "imagination": ("tvlg", "mb_policy_prob=1.0"),
    "ilqg50": ("tvlg", "mb_policy_prob=0.5"),
    "ilqg100": ("tvlg", "mb_policy_prob=0.0"),
    "nn": ("nn", "base"),
}


def variant_of(sweep_dir: Path, entry: dict) -> str:
    name = sweep_dir.name.split("-", 1)[1]
    return next(v for v, (s, label) in VARIANTS.items() if s == name and label == entry["label"])


def run_sweep(task: str, name: str, seeds: int, sets: list[str], out: Path) -> dict:
    from ddpg_jax.config import MB_KEYS
    from ddpg_jax.host import sweep

    if name == "naf":  # the plain program takes no model-based keys
        sets = [s for s in sets if s.split("=", 1)[0].replace("-", "_") not in MB_KEYS]
    extra_sets, grid = SWEEPS[name]
    return sweep.run_sweep(
        env=task,
        algo="naf",
        preset="fast",
        seeds=seeds,
        model_based=name != "naf",
        sets=[*sets, *extra_sets],
        grid=grid,
        out=out / f"{task}-{name}",
        overwrite=True,
        progress=False,
        record={"env": task, "variant": name, "seeds": seeds, "set": [*sets, *extra_sets], "grid": grid},
    )


def shared_sets(args) -> list[str]:
    sets = [
        f"total_steps={args.total_steps}",
        f"num_envs={args.num_envs}",
        f"updates_per_step={args.updates}",
        f"imagination_steps={args.imagination_steps}",
        f"eval_every={args.eval_every}",
    ]
    if args.tiny:
        warmup = 2 * args.num_envs * args.episode_length
        sets += ["batch_size=32", f"warmup_steps={warmup}", "replay_capacity=4096", "eval_episodes=2"]
        sets += ["imagination_capacity=2048", "actor_hidden=32,32", "nn_width=32", "norm=none"]
    return sets + list(args.set)


def plot(out: Path, rows: list[dict], path: Path, episode_length: int) -> None:
    """Median evaluation return over seeds against episodes, with the seeds' min–max band, per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for r in (r for r in rows if r["task"] == task):
            curves = []
            sweep_dir = out / f"{task}-{VARIANTS[r['variant']][0]}"
            for entry in sweep_entries(sweep_dir):
                if variant_of(sweep_dir, entry) != r["variant"]:
                    continue
                lines = (sweep_dir / entry["dir"] / "metrics.jsonl").read_text()
                curve = [json.loads(t) for t in lines.splitlines() if t.strip()]
                if not curve:
                    continue
                curves.append([(x["step"] / episode_length, x["eval/episodic_return"]) for x in curve])
            n = min(len(c) for c in curves)
            x = np.array([p[0] for p in curves[0][:n]])
            y = np.array([[p[1] for p in c[:n]] for c in curves])
            (line,) = ax.plot(x, np.median(y, 0), label=f"{r['variant']} ({r['reached']}/{r['seeds']})")
            ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.15)
        best = next(r["task_best"] for r in rows if r["task"] == task)
        ax.axhline(within(best), color="k", lw=0.5, ls=":")
        ax.set(title=task, xlabel="episodes", ylabel="evaluation return (median, seeds' range)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="reacher_easy,cartpole_swingup")
    p.add_argument("--sweeps", default=",".join(SWEEPS), help="which of the sweeps naf, tvlg, nn to run")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--total-steps", type=int, default=200_000)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--updates", type=int, default=2, help="I: real updates per vectorised env step")
    p.add_argument("--imagination-steps", type=int, default=10, help="l")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--set", action="append", default=[], help="more KEY=VALUE overrides for every variant")
    p.add_argument("--out", type=Path, default=Path("/tmp/naf-mb"))
    p.add_argument("--analyse", type=Path, default=None, help="only analyse sweeps already in this directory")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    args = p.parse_args(argv)
    names = args.sweeps.split(",")
    unknown = sorted(set(names) - set(SWEEPS))
    if unknown:
        p.error(f"unknown sweeps {unknown}; choose from {', '.join(SWEEPS)}")
    if args.tiny:
        args.seeds, args.num_envs, args.updates, args.imagination_steps = 2, 4, 1, 4
        args.total_steps, args.eval_every = (
            8 * args.num_envs * args.episode_length,
            4 * 4 * args.episode_length,
        )
    out = args.analyse or args.out
    if args.analyse is None:
        for task in args.tasks.split(","):
            for name in names:
                run_sweep(task, name, args.seeds, shared_sets(args), out)
    rows = analyse(out, args.episode_length, group=variant_of, column="variant")
    print(table(rows, column="variant"))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        # what each sweep was run with, from its own record (so also right under --analyse)
        sweeps = {
            d.name: json.loads((d / "sweep.json").read_text())["args"]
            for d in sorted(out.iterdir())
            if (d / "sweep.json").exists()
        }
        args.json.write_text(json.dumps({"sweeps": sweeps, "rows": rows}, indent=1))
    if args.plot:
        plot(out, rows, args.plot, args.episode_length)
    return 0


if __name__ == "__main__":
    sys.exit(main())
