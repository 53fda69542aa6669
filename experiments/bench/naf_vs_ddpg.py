"""NAF vs DDPG (issue: NAF): episodes to reach within 5% of the best return, and wall time.

For each task and algorithm, one `ddpg-jax sweep` of S seeds (one vmapped program, `fast` preset),
run one after another in this process. Then, per task, "the best return" is the highest evaluation
return any run of any algorithm reached, and for every run we record the first evaluation at which
its return is within 5% of it (≥ best − 0.05·|best|, i.e. 0.95 × best for a positive best; "—" when
never), in episodes (env steps / episode length, counting the episodes of all parallel envs) and in
wall seconds from the start of compiling.
Each run's own best (the within-5%-of-its-own-best point, the paper's convergence-speed reading)
is reported beside it.

`--analyse DIR` re-reads sweep directories already written (e.g. copied back from the GPU) instead
of training. `--tiny` shrinks everything to run on a CPU in CI.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path


def run_sweeps(tasks, algos, seeds, total_steps, out: Path, extra: list[str]) -> None:
    from ddpg_jax.host import sweep

    for task in tasks:
        for algo in algos:
            sweep.run_sweep(
                env=task,
                algo=algo,
                preset="fast",
                seeds=seeds,
                sets=[f"total_steps={total_steps}", *extra],
                out=out / f"{task}-{algo}",
                overwrite=True,
                progress=False,
            )


def _curve(run_dir: Path) -> list[dict]:
    return [json.loads(t) for t in (run_dir / "metrics.jsonl").read_text().splitlines() if t.strip()]


def within(best: float, fraction: float = 0.05) -> float:
    """The return that counts as within `fraction` of `best`: best − fraction·|best|."""
    return best - fraction * abs(best)


def first_within(curve: list[dict], target: float) -> dict | None:
    """The first log line whose evaluation return is ≥ target, else None."""
    return next((x for x in curve if x.get("eval/episodic_return", -1e30) >= target), None)


def sweep_entries(sweep_dir: Path) -> list[dict]:
    """index.json's entries; for a sweep stopped before it wrote them, the same from sweep.json and
    each run's config.json (its summary then has no timings)."""
    if (sweep_dir / "index.json").exists():
        return json.loads((sweep_dir / "index.json").read_text())
    entries = []
    for group in json.loads((sweep_dir / "sweep.json").read_text())["groups"]:
        for rel in group["runs"]:
            record = json.loads((sweep_dir / rel / "config.json").read_text())
            cfg = record["config"]
            label = record.get("sweep", {}).get("label", "base")
            summary = {"env": cfg["env"], "algo": cfg["algo"], "compile_seconds": None, "train_seconds": None}
            entries.append({"label": label, "seed": record["seed"], "dir": rel, "summary": summary})
    return entries


def analyse(out: Path, episode_length: int = 1000, group=None, column: str = "algo") -> list[dict]:
    """One row per (task, group) from the sweep directories in `out`.

    `group(sweep_dir, index_entry)` names a run's group (default: its algo); rows carry it as `column`.
    """
    sweeps = sorted(p for p in out.iterdir() if (p / "sweep.json").exists())
    runs: dict[tuple[str, str], list[tuple[int, list[dict], dict]]] = {}
    for sweep_dir in sweeps:
        for entry in sweep_entries(sweep_dir):
            s = entry["summary"]
            curve = _curve(sweep_dir / entry["dir"])
            if not curve:
                continue
            name = s["algo"] if group is None else group(sweep_dir, entry)
            runs.setdefault((s["env"], name), []).append((entry["seed"], curve, s))
    rows = []
    for task in sorted({t for t, _ in runs}):
        best = max(
            x["eval/episodic_return"] for (t, _), rs in runs.items() if t == task for _, c, _ in rs for x in c
        )
        for (t, name), rs in sorted(runs.items()):
            if t != task:
                continue
            per_seed = []
            for seed, curve, summary in sorted(rs, key=lambda r: r[0]):
                own = max(x["eval/episodic_return"] for x in curve)
                hit, hit_own = first_within(curve, within(best)), first_within(curve, within(own))
                per_seed.append(
                    {
                        "seed": seed,
                        "best": own,
                        "final": curve[-1]["eval/episodic_return"],
                        "episodes_to_95pct_task_best": hit["step"] / episode_length if hit else None,
                        "wall_s_to_95pct_task_best": hit["charts/wall_seconds"] if hit else None,
                        "episodes_to_95pct_own_best": hit_own["step"] / episode_length,
                        "compile_s": summary["compile_seconds"],
                        "train_s": summary["train_seconds"],
                    }
                )
            reached = [r["episodes_to_95pct_task_best"] for r in per_seed if r["episodes_to_95pct_task_best"]]
            rows.append(
                {
                    "task": task,
                    column: name,
                    "seeds": len(per_seed),
                    "task_best": best,
                    "reached": len(reached),
                    "median_episodes_to_95pct_task_best": statistics.median(reached) if reached else None,
                    "median_episodes_to_95pct_own_best": statistics.median(
                        r["episodes_to_95pct_own_best"] for r in per_seed
                    ),
                    "median_best": statistics.median(r["best"] for r in per_seed),
                    "median_final": statistics.median(r["final"] for r in per_seed),
                    "sweep_wall_s": None
                    if per_seed[0]["compile_s"] is None
                    else per_seed[0]["compile_s"] + per_seed[0]["train_s"],
                    "episodes_run": min(c[-1]["step"] for _, c, _ in rs) / episode_length,
                    "per_seed": per_seed,
                }
            )
    return rows


def table(rows: list[dict], column: str = "algo") -> str:
    fmt = lambda v: "—" if v is None else f"{v:.0f}"
    lines = [
        f"| task | {column} | seeds | within 5% of task best (reached) | median episodes to it | "
        "median episodes to 95% of own best | median best / final | sweep wall s |",
        "|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for r in rows:
        reached = f"{r['reached']} / {r['seeds']} (best {r['task_best']:.0f})"
        to_task = fmt(r["median_episodes_to_95pct_task_best"])
        to_own = fmt(r["median_episodes_to_95pct_own_best"])
        returns = f"{r['median_best']:.0f} / {r['median_final']:.0f}"
        lines.append(
            f"| {r['task']} | {r[column]} | {r['seeds']} | {reached} | {to_task} | {to_own} | {returns}"
            f" | {fmt(r['sweep_wall_s'])} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="cartpole_swingup,reacher_easy")
    p.add_argument("--algos", default="ddpg,naf")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--total-steps", type=int, default=300_000)
    p.add_argument("--out", type=Path, default=Path("/tmp/naf-vs-ddpg"))
    p.add_argument("--analyse", type=Path, default=None, help="only analyse sweeps already in this directory")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    args = p.parse_args(argv)
    out = args.analyse or args.out
    episode_length = 1000
    if args.analyse is None:
        extra = []
        if args.tiny:
            from experiments.bench.common import TINY_RUN

            episode_length = TINY_RUN["episode_length"]
            extra = [f"{k}={v}" for k, v in TINY_RUN.items() if k != "total_steps"]
            args.total_steps, args.seeds = 384, 2
        run_sweeps(args.tasks.split(","), args.algos.split(","), args.seeds, args.total_steps, out, extra)
    rows = analyse(out, episode_length)
    print(table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
