"""Normalised scores, as in Lillicrap et al. 2015 (DDPG) Table 1:

    score = (R − R_random) / (R_iLQG − R_random)

0 is the uniform random policy and 1 the iLQG planner on the true model (`host.planner`); both
anchors come from anchors files. The package ships the measured ones (`ddpg_jax/host/anchors/`,
found from any working directory); `--anchors PATH` adds or replaces tasks. Runs are grouped into
configs as `ddpg-jax report` groups them (task, algorithm, preset and the values that differ), so
two τ values or a separate solo run are never pooled into one row; per group the table gives the
average and the best over seeds of the final and of the best evaluation return, like the paper's
R_av / R_best columns, a 95% bootstrap interval of the average (seeds resampled, `host.statistics`)
and, for the six tasks of the paper's table, its R_av,lowd beside it (`PAPER`).

`curves` normalises the runs' evaluation histories the same way, per config, for the paper's
Figure 2 (normalised return against environment steps, mean over seeds with the best and worst
seed shaded; `ddpg-jax score --plots DIR`, drawn by `host.plots.plot_scores`), and `q_returns`
pools each config's Q estimates and observed returns for its Figure 3 (`host.plots.plot_q_returns`).

Anchors computed on shorter episodes than a run's (`plan --steps`, `full_episode: false`) are
refused for that run unless asked for: a 100-step planner return says nothing of 1 000-step runs.

Public: `load_anchors`, `find_runs`, `normalise`, `score_runs`, `format_table`, `curves`,
`q_returns`, `PAPER`
(`ddpg-jax score`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ddpg_jax.config import ConfigError
from ddpg_jax.host import rundir
from ddpg_jax.host.report import Group, Run, aligned_curves, group_runs, load_run
from ddpg_jax.host.statistics import stratified_bootstrap

DEFAULT_ANCHORS = Path(__file__).with_name("anchors")
"""The anchors measured for this package (`benchmarks/RESULTS.md`, "iLQG planner anchors")."""

PAPER: dict[str, float] = {
    "pendulum_swingup": 0.946,
    "cartpole_swingup": 0.844,
    "reacher_easy": 0.720,
    "cheetah_run": 0.903,
    "walker_walk": 0.705,
    "hopper_stand": 0.676,
}
"""DDPG's R_av,lowd (Lillicrap et al. 2015, Table 1: final normalised return, low-dimensional
observations, mean of 5 runs) keyed by the DM Control task nearest to the paper's own MuJoCo task
(pendulum, cart-pole swing-up, reacher, cheetah, walker2d, hopper): same kind of body and goal, not
the same model or reward, so a comparison, not a reproduction of the number."""


def load_anchors(paths: list[str | Path]) -> dict[str, dict[str, Any]]:
    """Task → anchor record from anchors files or directories of them (*.json, recursively).

    A file is `{"format": "ddpg-jax/anchors/1", "tasks": {task: record}}`; a record has
    `planner.mean` and `random.mean`. Later paths override earlier ones task by task; a path that
    does not exist is a one-line error.
    """
    anchors: dict[str, dict[str, Any]] = {}
    for p in map(Path, paths):
        if not p.exists():
            raise ConfigError(f"anchors path {p} does not exist")
        for f in sorted(p.rglob("*.json")) if p.is_dir() else [p]:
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
        runs.update(r.resolve() for r in found)  # one directory, however it was spelled
    return sorted(runs)


def normalise(R: float, random: float, planner: float) -> float:
    """(R − R_random) / (R_iLQG − R_random)."""
    if planner == random:
        return math.nan
    return (R - random) / (planner - random)


def _check_anchor(run: Run, anchor: dict[str, Any], allow_partial: bool) -> None:
    record = rundir.read_config_record(run.path)
    length = record["config"].get("episode_length") or (record.get("spec") or {}).get("episode_length")
    steps = anchor.get("episode_steps")
    # A run at the task's own length (episode_length 0) needs full-episode anchors.
    partial = (length and steps and steps != length) or (not length and anchor.get("full_episode") is False)
    if partial and not allow_partial:
        raise ConfigError(
            f"anchors for '{run.env}' ({anchor['source']}) come from {steps}-step episodes, the run "
            f"{run.path} from {length or 'full'}-step ones: plan full episodes, or pass "
            "--allow-partial-anchors"
        )


def _bounds(group: Group, anchors: dict[str, dict[str, Any]]) -> tuple[float, float, dict[str, Any]]:
    if group.env not in anchors:
        raise ConfigError(
            f"no anchors for task '{group.env}': run `ddpg-jax plan --env {group.env} --out DIR` "
            "and pass --anchors DIR"
        )
    a = anchors[group.env]
    return float(a["random"]["mean"]), float(a["planner"]["mean"]), a


def score_runs(
    runs: list[Path],
    anchors: dict[str, dict[str, Any]],
    *,
    allow_partial: bool = False,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Per-run scores and per-config aggregates (average and best over a config's seeds).

    `final_score_ci` is the 95% percentile-bootstrap interval of `final_score_avg` from `n_boot`
    resamples of the config's seeds (numpy Generator seeded by `seed`); one seed gives the point.
    """
    loaded = [load_run(r) for r in runs]
    rows, groups = [], []
    for group in group_runs(loaded):
        lo, hi, a = _bounds(group, anchors)
        members = []
        for run in group.runs:
            _check_anchor(run, a, allow_partial)
            members.append(
                {
                    "run": str(run.path),
                    "env": run.env,
                    "config": group.label,
                    "seed": run.seed,
                    "final_return": run.final,
                    "best_return": run.best,
                    "final_score": normalise(run.final, lo, hi),
                    "best_score": normalise(run.best, lo, hi),
                }
            )
        rows += members
        mean = lambda k: sum(r[k] for r in members) / len(members)  # noqa: B023, E731
        _, ci_lo, ci_hi = stratified_bootstrap(
            [[r["final_score"] for r in members]], "mean", n_boot=n_boot, seed=seed
        )
        groups.append(
            {
                "env": group.env,
                "config": group.label,
                "seeds": len(members),
                "random_return": lo,
                "ilqg_return": hi,
                "anchor_steps": a.get("episode_steps"),
                "anchors": a["source"],
                "final_return_avg": mean("final_return"),
                "final_return_best": max(r["final_return"] for r in members),
                "final_score_avg": mean("final_score"),
                "final_score_ci": [float(ci_lo), float(ci_hi)],
                "final_score_best": max(r["final_score"] for r in members),
                "best_score_avg": mean("best_score"),
                "best_score_best": max(r["best_score"] for r in members),
                "paper_final_score_avg": PAPER.get(group.env),
            }
        )
    return {"runs": rows, "groups": groups}


def curves(runs: list[Path], anchors: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Normalised learning curves per config: the evaluation steps every seed logged, and per seed
    the normalised evaluation return there (`scores`, [seeds, steps]) with its mean, min and max
    over seeds. Configs whose seeds share no evaluation step are left out."""
    out = []
    for group in group_runs([load_run(r) for r in runs]):
        lo, hi, _ = _bounds(group, anchors)
        found = aligned_curves(group.runs)
        if found is None:
            continue
        logged, steps, values = found
        scores = (values - lo) / (hi - lo) if hi != lo else np.full_like(values, np.nan)
        out.append(
            {
                "env": group.env,
                "config": group.label,
                "seeds": [r.seed for r in logged],
                "steps": steps.tolist(),
                "scores": scores.tolist(),
                "mean": scores.mean(axis=0).tolist(),
                "min": scores.min(axis=0).tolist(),
                "max": scores.max(axis=0).tolist(),
            }
        )
    return out


def q_returns(runs: list[Path]) -> list[dict[str, Any]]:
    """Per config, the critic's estimate Q(s₀, μ(s₀)) against the observed discounted return of every
    evaluation episode of every seed (`rundir.read_q_returns`), pooled — the paper's Figure 3
    ("test episodes on 5 replicas"). Unnormalised: both are in the reward's units. Configs without
    one such pair are left out."""
    out = []
    for group in group_runs([load_run(r) for r in runs]):
        pairs = [rundir.read_q_returns(r.path) for r in group.runs]
        q, disc = np.concatenate([q for q, _ in pairs]), np.concatenate([d for _, d in pairs])
        if q.size:
            out.append(
                {
                    "env": group.env,
                    "config": group.label,
                    "seeds": [r.seed for r in group.runs],
                    "q": q.tolist(),
                    "disc": disc.tolist(),
                }
            )
    return out


def format_table(result: dict[str, Any]) -> str:
    """The paper-style table: per config, R_av / R_best of the normalised final and best-eval scores,
    the 95% interval of R_av, and the paper's R_av,lowd where it has the task."""
    width = max([len(g["config"]) for g in result["groups"]] + [6])
    head = (
        f"{'task':<20} {'config':<{width}} {'seeds':>5} {'random':>8} {'iLQG':>8} {'R_av':>7} "
        f"{'95% CI':>15} {'R_best':>7} {'Rmax_av':>8} {'Rmax_best':>9} {'paper':>6}"
    )
    lines = [head, "-" * len(head)]
    for g in result["groups"]:
        ci = "[{:.3f}, {:.3f}]".format(*g["final_score_ci"])
        paper = g.get("paper_final_score_avg")
        lines.append(
            f"{g['env']:<20} {g['config']:<{width}} {g['seeds']:>5} {g['random_return']:>8.1f} "
            f"{g['ilqg_return']:>8.1f} {g['final_score_avg']:>7.3f} {ci:>15} {g['final_score_best']:>7.3f} "
            f"{g['best_score_avg']:>8.3f} {g['best_score_best']:>9.3f} "
            f"{'' if paper is None else format(paper, '.3f'):>6}"
        )
    lines.append(
        "R: final eval return, Rmax: best eval return; normalised (R - random) / (iLQG - random); "
        "95% CI: bootstrap over seeds of R_av; paper: DDPG's R_av,lowd (Table 1, the nearest task)."
    )
    return "\n".join(lines)
