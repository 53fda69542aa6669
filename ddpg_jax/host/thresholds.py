"""Time to a return and stability after it (issue #20), per seed and per config, for `ddpg-jax
report --threshold R`.

A run *reaches* R at its first evaluation ≥ R; it is *stable* when the median of its evaluations
after that one is ≥ 0.9 R (undecided when it never reached R or nothing was evaluated after).
Medians over seeds count a seed that never reached R as infinitely late.

Public: `time_to_score`, `summary`, `markdown` (used by `host.report_markdown`; `time_to_score` also by the
recipe search, `experiments/bench/recipe.py`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def time_to_score(returns: np.ndarray, threshold: float, stable_ratio: float = 0.9) -> dict[str, Any]:
    """Where a run first reaches `threshold`, and whether it stays there (issue #20's stability).

    `returns` [T] are a run's evaluation returns in step order. `index` is the first t with
    returns[t] ≥ threshold (None if none); `later_ratio` = median(returns[index+1:]) / threshold, the
    evaluations after that first one (None when there are none); `stable` = later_ratio ≥
    `stable_ratio` (None when undecided: never reached, or nothing evaluated after).
    """
    hits = np.flatnonzero(np.asarray(returns) >= threshold)
    if not hits.size:
        return {"index": None, "later_ratio": None, "stable": None}
    later = np.asarray(returns)[hits[0] + 1 :]
    ratio = float(np.median(later) / threshold) if later.size else None
    return {
        "index": int(hits[0]),
        "later_ratio": ratio,
        "stable": None if ratio is None else ratio >= stable_ratio,
    }


def summary(runs: Sequence[Any], threshold: float) -> dict[str, Any]:
    """Per seed of a config (its runs: `host.report.Run`s, read for seed, steps, returns, walls and
    best): env steps and wall seconds to the first evaluation ≥ `threshold` and
    the stability after it (`time_to_score`); per config the seeds that reached it and the medians
    over seeds, a seed that never reached it counting as infinitely late (None if that is the median)."""
    per_seed = []
    for r in runs:
        t = time_to_score(r.returns, threshold)
        i = t["index"]
        wall = None if i is None or r.walls is None or not np.isfinite(r.walls[i]) else float(r.walls[i])
        per_seed.append(
            {
                "seed": r.seed,
                "env_steps": None if i is None else int(r.steps[i]),
                "wall_seconds": wall,
                "later_ratio": t["later_ratio"],
                "stable": t["stable"],
                "best": r.best,
            }
        )

    def median(key: str) -> float | None:
        m = float(np.median([math.inf if p[key] is None else p[key] for p in per_seed]))
        return None if math.isinf(m) else m

    decided = [p["stable"] for p in per_seed if p["stable"] is not None]
    return {
        "threshold": threshold,
        "reached": sum(p["env_steps"] is not None for p in per_seed),
        "stable": sum(decided),
        "decided": len(decided),
        "median_env_steps": median("env_steps"),
        "median_wall_seconds": median("wall_seconds"),
        "per_seed": per_seed,
    }


def _md(text: str) -> str:
    return text.replace("|", "\\|")  # a Markdown table cell


def _or_dash(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def markdown(configs: list[dict[str, Any]]) -> list[str]:
    """The report's Markdown lines for the configs that have a "threshold" summary (none: [])."""
    scored = [c for c in configs if c.get("threshold")]
    if not scored:
        return []
    lines = [
        "",
        "## Time to a return",
        "",
        "First evaluation at or above R: env steps, and the process's wall seconds there (compile "
        "included). Stable: the median of the evaluations after that first one is ≥ 0.9 R. Medians "
        "over seeds count a seed that never reached R as infinitely late (-).",
        "",
        "| env | config | R | reached | median env steps | median wall s | stable |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for c in scored:
        t, name = c["threshold"], f"| {_md(c['env'])} | {_md(c['label'])}"
        lines.append(
            f"{name} | {t['threshold']:g} | {t['reached']}/{c['n']} "
            f"| {_or_dash(t['median_env_steps'], '.0f')} | {_or_dash(t['median_wall_seconds'], '.1f')} "
            f"| {t['stable']}/{t['decided']} |"
        )
    lines += [
        "",
        "| env | config | seed | env steps to R | wall s | later median / R | best |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for c in scored:
        name = f"| {_md(c['env'])} | {_md(c['label'])}"
        for p in c["threshold"]["per_seed"]:
            cells = [
                _or_dash(p[k], f)
                for k, f in (("env_steps", "d"), ("wall_seconds", ".1f"), ("later_ratio", ".3f"))
            ]
            lines.append(f"{name} | {p['seed']} | {' | '.join(cells)} | {p['best']:.1f} |")
    return lines
