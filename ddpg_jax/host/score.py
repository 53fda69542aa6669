"""Normalised scores, as in Lillicrap et al. 2015 (DDPG) Table 1:

    score = (R − R_random) / (R_iLQG − R_random)

0 is the uniform random policy and 1 the iLQG planner on the true model (`ddpg_jax.planner`); both
anchors come from anchors files (`ddpg-jax plan` writes them; `benchmarks/anchors/` holds the
committed ones). Per task the table gives the average and the best over seeds, of the final and of
the best evaluation return, like the paper's R_av / R_best columns.

Public: `load_anchors`, `find_runs`, `normalise`, `score_runs`, `format_table` (`ddpg-jax score`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ddpg_jax.config import ConfigError
from ddpg_jax.host import rundir

DEFAULT_ANCHORS = "benchmarks/anchors"


def load_anchors(paths: list[str | Path]) -> dict[str, dict[str, Any]]:
    """Task → anchor record from anchors files or directories of them (*.json, recursively).

    A file is `{"format": "ddpg-jax/anchors/1", "tasks": {task: record}}`; a record has
    `planner.mean` and `random.mean`. Later paths override earlier ones task by task.
    """
    anchors: dict[str, dict[str, Any]] = {}
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(p.rglob("*.json"))
        elif p.is_file():
            files = [p]
        else:
            continue  # a missing default directory simply holds no anchors
        for f in files:
            data = rundir.read_json(f)
            if not isinstance(data, dict) or not isinstance(data.get("tasks"), dict):
                continue  # not an anchors file
            for task, rec in data["tasks"].items():
                try:
                    float(rec["planner"]["mean"]), float(rec["random"]["mean"])
                except (KeyError, TypeError, ValueError):
                    raise ConfigError(f"{f}: anchors for '{task}' lack planner.mean / random.mean") from None
                anchors[task] = {**rec, "source": str(f)}
    return anchors


def find_runs(paths: list[str | Path]) -> list[Path]:
    """Finished run directories (holding summary.json) at or anywhere below each path, sorted."""
    runs: set[Path] = set()
    for p in map(Path, paths):
        if not p.is_dir():
            raise ConfigError(f"{p} is not a directory")
        found = [r for r in rundir.find_runs(p) if (r / rundir.SUMMARY).is_file()]
        if not found:
            raise ConfigError(f"no run directory (summary.json) at or below {p}")
        runs.update(found)
    return sorted(runs)


def normalise(R: float, random: float, planner: float) -> float:
    """(R − R_random) / (R_iLQG − R_random)."""
    if planner == random:
        return math.nan
    return (R - random) / (planner - random)


def _plan_hint(task: str) -> str:
    return (
        f"no anchors for task '{task}': run `ddpg-jax plan --env {task} --out benchmarks/anchors/{task}` "
        "or pass --anchors PATH"
    )


def score_runs(runs: list[Path], anchors: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per-run scores and per-task aggregates (average and best over seeds)."""
    rows = []
    for run in runs:
        s = rundir.read_summary(run)
        try:
            task = str(s["env"])
            final, best = float(s["final_eval_return"]), float(s["best_eval_return"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError(
                f"{run / 'summary.json'} lacks env / final_eval_return / best_eval_return"
            ) from None
        if task not in anchors:
            raise ConfigError(_plan_hint(task))
        a = anchors[task]
        lo, hi = float(a["random"]["mean"]), float(a["planner"]["mean"])
        rows.append(
            {
                "run": str(run),
                "env": task,
                "seed": s.get("seed"),
                "final_return": final,
                "best_return": best,
                "final_score": normalise(final, lo, hi),
                "best_score": normalise(best, lo, hi),
            }
        )
    tasks = {}
    for task in sorted({r["env"] for r in rows}):
        rs = [r for r in rows if r["env"] == task]
        a = anchors[task]
        mean = lambda k: sum(r[k] for r in rs) / len(rs)  # noqa: B023
        tasks[task] = {
            "seeds": len(rs),
            "random_return": float(a["random"]["mean"]),
            "ilqg_return": float(a["planner"]["mean"]),
            "anchor_steps": a.get("episode_steps"),
            "anchors": a["source"],
            "final_return_avg": mean("final_return"),
            "final_return_best": max(r["final_return"] for r in rs),
            "final_score_avg": mean("final_score"),
            "final_score_best": max(r["final_score"] for r in rs),
            "best_score_avg": mean("best_score"),
            "best_score_best": max(r["best_score"] for r in rs),
        }
    return {"runs": rows, "tasks": tasks}


def format_table(result: dict[str, Any]) -> str:
    """The paper-style table: per task, R_av / R_best of the normalised final and best-eval scores."""
    head = (
        f"{'task':<22} {'seeds':>5} {'random':>9} {'iLQG':>9} {'R_av':>7} {'R_best':>7} "
        f"{'Rmax_av':>8} {'Rmax_best':>9}"
    )
    lines = [head, "-" * len(head)]
    for task, t in result["tasks"].items():
        lines.append(
            f"{task:<22} {t['seeds']:>5} {t['random_return']:>9.1f} {t['ilqg_return']:>9.1f} "
            f"{t['final_score_avg']:>7.3f} {t['final_score_best']:>7.3f} "
            f"{t['best_score_avg']:>8.3f} {t['best_score_best']:>9.3f}"
        )
    lines.append("R: final eval return, Rmax: best eval return; normalised (R - random) / (iLQG - random).")
    return "\n".join(lines)
