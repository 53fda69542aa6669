"""A report's Markdown (`ddpg-jax report` writes it to report.md): the configs' statistics over
seeds as `host.report.summarize` computes them: one table of the configs, one across tasks."""

from __future__ import annotations

from typing import Any

from ddpg_jax.host.statistics import STATISTICS  # mean, median, IQM: the tables' columns, in order
from ddpg_jax.host.thresholds import markdown as threshold_markdown


def _cell(est: dict[str, Any], n: int) -> str:
    if n == 1:
        return f"{est['point']:.2f}"
    lo, hi = est["ci"]
    return f"{est['point']:.2f} [{lo:.2f}, {hi:.2f}]"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def to_markdown(report: dict[str, Any], title: str = "") -> str:
    """The report's Markdown: one table of configs, one across tasks where there is one."""
    b = report["bootstrap"]
    lines = [
        f"# Report{': ' + title if title else ''}",
        "",
        f"{_plural(report['n_runs'], 'run')} in {_plural(report['n_configs'], 'config')}. "
        "Final = last evaluation, best = best evaluation during training (mean return of the "
        "deterministic policy). Each cell: estimate "
        f"[{b['confidence']:.0%} CI], stratified percentile bootstrap over seeds ({b['resamples']} "
        f"resamples, seed {b['seed']}).",
        "",
        "| env | config | n | final mean | final median | final IQM | best mean | best median | best IQM "
        "| env steps |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in report["configs"]:
        n = c["n"]
        cells = [_cell(c[which][stat], n) for which in ("final", "best") for stat in STATISTICS]
        steps = f"{c['env_steps']:.0f}" if c["env_steps"] is not None else "-"
        mark = " (incomplete)" if c["incomplete"] else ""
        label = _md_escape(c["label"]) + mark
        lines.append(f"| {_md_escape(c['env'])} | {label} | {n} | {' | '.join(cells)} | {steps} |")
    if any(c["n"] == 1 for c in report["configs"]):
        lines += ["", "n=1: a single seed, so no confidence interval (it degenerates to the value)."]
    incomplete = [p for c in report["configs"] for p in c["incomplete"]]
    if incomplete:
        lines += [
            "",
            "Incomplete runs (no summary.json; final/best from metrics.jsonl): " + ", ".join(incomplete),
        ]
    if report["aggregates"]:
        lines += [
            "",
            "## Across tasks",
            "",
            "Seeds resampled within each task (stratum); raw returns, so tasks with larger returns weigh "
            "more.",
            "",
            "| config | tasks | runs | final mean | final median | final IQM | best mean | best median "
            "| best IQM |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for a in report["aggregates"]:
            cells = [_cell(a[which][stat], a["n"]) for which in ("final", "best") for stat in STATISTICS]
            envs = ", ".join(_md_escape(e) for e in a["envs"])
            lines.append(f"| {_md_escape(a['label'])} | {envs} | {a['n']} | {' | '.join(cells)} |")
    lines += threshold_markdown(report["configs"])
    if report.get("skipped"):
        lines += ["", "Skipped: " + "; ".join(f"{p} ({why})" for p, why in report["skipped"])]
    if report.get("plots"):
        lines += ["", "Learning curves: " + ", ".join(report["plots"])]
    if report.get("videos"):
        lines += ["", "Videos of the greedy policies: " + ", ".join(f"[{v}]({v})" for v in report["videos"])]
    return "\n".join(lines) + "\n"
