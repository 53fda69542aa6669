"""`ddpg-jax report DIR`: per-config statistics over seeds, bootstrap confidence intervals, learning curves.

DIR is one run directory (config.json, metrics.jsonl, summary.json; see `host.rundir`) or a sweep
directory holding run directories at any depth (an index.json beside them is ignored: each run's own
config.json is the record). Runs are grouped into *configs* by (env, algo, preset) and by the Config /
HParams values that differ between runs of the same algo and preset on some task; the seed never
splits a config. A config is labelled like ``ddpg/fast critic_lr=0.001``.

Per config, over its seeds, for the final and the best evaluation return:

* mean, median and IQM with 95% stratified bootstrap intervals (`host.statistics`).

When a config (algo, preset, swept values) was run on several tasks, an extra table aggregates over
tasks, again resampling seeds within each task so that a resample never trades one task's runs for
another's. Those aggregates use raw returns: tasks with larger returns weigh more.

With `--threshold R` (or TASK=R), per config and per seed: env steps and wall seconds to the first
evaluation ≥ R, and whether the run stays there (the median of the later evaluations ≥ 0.9 R).

Learning curves: per config, evaluation return vs environment step, runs aligned on the steps they
all logged, IQM with its 95% bootstrap band and the mean; PNGs under OUT/plots/ (OUT is DIR unless
--out is given), plus one overlay per task with several configs. The Markdown table goes to
OUT/report.md and stdout, everything in machine-readable form to OUT/report.json.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import zlib
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ddpg_jax.config import Config, ConfigError, HParams
from ddpg_jax.host import rundir
from ddpg_jax.host.plots import plot_curves
from ddpg_jax.host.report_markdown import to_markdown
from ddpg_jax.host.statistics import STATISTICS, stratified_bootstrap
from ddpg_jax.host.thresholds import summary as threshold_summary

# Fill the keys a run's config.json predates (they ran at these defaults); its names stay its own.
CONFIG_DEFAULTS = {
    f.name: f.default
    for f in dataclasses.fields(Config)
    if f.default is not dataclasses.MISSING and f.name not in ("env", "algo", "preset")
}

# Config fields that only concern bookkeeping: runs that differ in them are still the same config.
IGNORED_KEYS = frozenset({"checkpoint_every", "keep_checkpoints"})


@dataclasses.dataclass
class Run:
    """One run directory as the report sees it."""

    path: Path
    env: str
    algo: str
    preset: str
    seed: int
    params: dict[str, Any]
    """Config and HParams values (hashable, floats rounded to 6 significant digits), minus env/algo/preset."""
    final: float
    best: float
    steps: np.ndarray
    returns: np.ndarray
    """Evaluation return at each logged step (the last line wins if a resumed run logged a step twice)."""
    walls: np.ndarray | None = None
    """charts/wall_seconds at each of `steps` (process wall since its start, compile included; NaN
    where not logged), or None."""
    env_steps: int | None = None
    train_seconds: float | None = None
    complete: bool = True
    """False when summary.json is missing (an unfinished run): final/best then come from metrics.jsonl."""


def _hashable(v: Any) -> Any:
    if isinstance(v, list | tuple):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    if isinstance(v, float) and np.isfinite(v):
        return float(f"{v:.6g}")
    return v


def _finite(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def load_run(path: str | Path) -> Run:
    """Read one run directory; raises ValueError when it has no finite evaluation return."""
    path = Path(path)
    data = rundir.read_config_record(path)
    cfg = {**CONFIG_DEFAULTS, **data.get("config", {})}  # keys added later ran at their defaults (off)
    cfg["eval_inline"] = Config(eval_inline=cfg["eval_inline"]).eval_inline  # older files: bools
    hp = {**HParams()._asdict(), **data.get("hparams", {})}
    summary = rundir.read_summary(path) or {}
    steps, returns = rundir.read_curve(path)
    # when each evaluation was known: the wall time of the line that logged it (`eval/step` inline)
    walls = {
        int(line.get("eval/step", line["step"])): line["charts/wall_seconds"]
        for line in rundir.read_metrics(path)
        if "eval/episodic_return" in line and "step" in line and "charts/wall_seconds" in line
    }
    final, best = _finite(summary.get("final_eval_return")), _finite(summary.get("best_eval_return"))
    if final is None and returns.size:
        final = float(returns[-1])
    if best is None and returns.size:
        best = float(returns.max())
    if final is None or best is None:
        raise ValueError("no finite evaluation return (summary.json / metrics.jsonl)")
    names = {k: cfg.pop(k, summary.get(k, "?")) for k in ("env", "algo", "preset")}
    params = {k: _hashable(v) for k, v in {**cfg, **hp}.items() if k not in IGNORED_KEYS}
    env_steps = summary.get("env_steps")
    return Run(
        path=path,
        env=str(names["env"]),
        algo=str(names["algo"]),
        preset=str(names["preset"]),
        seed=int(data.get("seed", summary.get("seed", -1))),
        params=params,
        final=final,
        best=best,
        steps=steps,
        returns=returns,
        walls=np.array([walls.get(k, np.nan) for k in steps.tolist()], dtype=np.float64),
        env_steps=int(env_steps) if env_steps is not None else (int(steps[-1]) if steps.size else None),
        train_seconds=_finite(summary.get("train_seconds")),
        complete=bool(summary),
    )


# Configs --------------------------------------------------------------------------------------------


def format_value(v: Any) -> str:
    """A parameter value as it appears in a config label (0.001, 256x256, True)."""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple):
        return "x".join(format_value(x) for x in v)
    return str(v)


@dataclasses.dataclass
class Group:
    """The runs (seeds) of one config on one task."""

    env: str
    algo: str
    preset: str
    swept: tuple[tuple[str, Any], ...]
    """The parameters that tell this config apart from the others of its algo and preset."""
    runs: list[Run]

    @property
    def label(self) -> str:
        return " ".join([f"{self.algo}/{self.preset}", *(f"{k}={format_value(v)}" for k, v in self.swept)])

    @property
    def n(self) -> int:
        return len(self.runs)


_MISSING = object()


def group_runs(runs: Sequence[Run]) -> list[Group]:
    """Group runs into configs (sorted by env, then label).

    A parameter belongs in the labels of an (algo, preset) when it takes more than one value among
    that algo and preset's runs on some task; parameters that differ only between tasks (e.g. a
    per-task episode length) do not split configs, since env already does. A seed found twice in
    one config (a sweep and its repetition, both under the directories given) is refused with a
    one-line `ConfigError`: counted twice, it would narrow the interval over seeds.
    """
    by_method: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        by_method[(r.algo, r.preset)].append(r)
    groups: dict[tuple, Group] = {}
    for (algo, preset), rs in by_method.items():
        swept: set[str] = set()
        for env in {r.env for r in rs}:
            on_env = [r for r in rs if r.env == env]
            for k in set().union(*(r.params for r in on_env)):
                if len({repr(r.params.get(k, _MISSING)) for r in on_env}) > 1:
                    swept.add(k)
        keys = sorted(swept)
        for r in sorted(rs, key=lambda r: (r.seed, str(r.path))):
            values = tuple((k, r.params.get(k)) for k in keys)
            gkey = (r.env, algo, preset, repr(values))
            if gkey not in groups:
                groups[gkey] = Group(r.env, algo, preset, values, [])
            group = groups[gkey]
            twin = next((o for o in group.runs if r.seed >= 0 and o.seed == r.seed), None)  # -1: no seed
            if twin is not None:
                raise ConfigError(
                    f"seed {r.seed} of {r.env} {group.label} is in two run directories ({twin.path}, "
                    f"{r.path}): point at one of them"
                )
            group.runs.append(r)
    return sorted(groups.values(), key=lambda g: (g.env, g.label))


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _estimates(strata: Sequence[np.ndarray], n_boot: int, rng: np.random.Generator) -> dict[str, Any]:
    out = {}
    for name in STATISTICS:
        point, lo, hi = stratified_bootstrap(strata, name, n_boot=n_boot, seed=rng)
        out[name] = {"point": float(point), "ci": [float(lo), float(hi)]}
    return out


def aligned_curves(runs: Sequence[Run]) -> tuple[list[Run], np.ndarray, np.ndarray] | None:
    """The runs that logged evaluations, the steps all of them logged ([T]) and their evaluation
    returns there ([runs, T]); None when no step is shared."""
    logged = [r for r in runs if r.steps.size]
    steps = functools.reduce(np.intersect1d, [r.steps for r in logged]) if logged else np.zeros(0)
    if not steps.size:
        return None
    return logged, steps, np.stack([r.returns[np.searchsorted(r.steps, steps)] for r in logged])


def _curve(group: Group, n_boot: int, rng: np.random.Generator) -> dict[str, Any] | None:
    found = aligned_curves(group.runs)
    if found is None:
        return None
    curves, steps, values = found
    out: dict[str, Any] = {"steps": steps.tolist(), "n": len(curves), "runs": values.tolist()}
    for name in ("mean", "iqm"):
        point, lo, hi = stratified_bootstrap([values], name, n_boot=n_boot, seed=rng)
        out[name] = {"point": np.atleast_1d(point).tolist(), "lo": lo.tolist(), "hi": hi.tolist()}
    return out


def summarize(
    groups: Sequence[Group], *, n_boot: int = 2000, seed: int = 0, thresholds: dict[str, float] | None = None
) -> dict[str, Any]:
    """Statistics of every config (and of configs run on several tasks), as JSON-ready dicts.

    `thresholds` (task → return; the key "*" for every task) adds each config's time to that return
    and its stability after (`thresholds.summary`) under "threshold"."""
    thresholds = thresholds or {}
    configs = []
    for g in groups:
        threshold = thresholds.get(g.env, thresholds.get("*"))
        rng = _rng(seed, f"{g.env}|{g.label}")
        final = np.array([r.final for r in g.runs])
        best = np.array([r.best for r in g.runs])
        env_steps = [r.env_steps for r in g.runs if r.env_steps is not None]
        seconds = [r.train_seconds for r in g.runs if r.train_seconds is not None]
        configs.append(
            {
                "env": g.env,
                "algo": g.algo,
                "preset": g.preset,
                "label": g.label,
                "swept": {k: v for k, v in g.swept},
                "n": g.n,
                "seeds": [r.seed for r in g.runs],
                "runs": [str(r.path) for r in g.runs],
                "incomplete": [str(r.path) for r in g.runs if not r.complete],
                "final": {"values": final.tolist(), **_estimates([final], n_boot, rng)},
                "best": {"values": best.tolist(), **_estimates([best], n_boot, rng)},
                "env_steps": float(np.mean(env_steps)) if env_steps else None,
                "train_seconds": float(np.mean(seconds)) if seconds else None,
                "curve": _curve(g, n_boot, rng),
                "threshold": None if threshold is None else threshold_summary(g.runs, threshold),
            }
        )
    by_label: dict[str, list[Group]] = defaultdict(list)
    for g in groups:
        by_label[g.label].append(g)
    aggregates = []
    for label, gs in sorted(by_label.items()):
        if len(gs) < 2:
            continue
        rng = _rng(seed, f"across tasks|{label}")
        aggregates.append(
            {
                "label": label,
                "envs": [g.env for g in gs],
                "n": sum(g.n for g in gs),
                "final": _estimates([np.array([r.final for r in g.runs]) for g in gs], n_boot, rng),
                "best": _estimates([np.array([r.best for r in g.runs]) for g in gs], n_boot, rng),
            }
        )
    return {
        "n_runs": sum(g.n for g in groups),
        "n_configs": len(groups),
        "bootstrap": {
            "resamples": n_boot,
            "confidence": 0.95,
            "seed": seed,
            "method": "stratified percentile",
        },
        "configs": configs,
        "aggregates": aggregates,
    }


def make_report(
    root: str | Path,
    out: str | Path | None = None,
    *,
    n_boot: int = 2000,
    seed: int = 0,
    plots: bool = True,
    thresholds: dict[str, float] | None = None,
) -> tuple[dict[str, Any], str]:
    """Find, group and summarise the runs under `root`; write report.md, report.json and plots/ to `out`.
    `thresholds` as in `summarize`.

    Returns the report dict (as written to report.json) and its Markdown. Raises ValueError when
    `root` holds no usable run, and `ConfigError` when a seed of one config is in two run directories.
    """
    root = Path(root)
    out = Path(out) if out is not None else root
    if not root.is_dir():
        raise ValueError(f"{root} is not a directory")
    runs, skipped = [], []
    for path in rundir.find_runs(root):
        try:
            runs.append(load_run(path))
        except (OSError, ValueError, TypeError) as err:
            skipped.append((str(path), str(err).splitlines()[0] if str(err) else type(err).__name__))
    if not runs:
        why = f"; skipped {len(skipped)}: {skipped[0][1]}" if skipped else ""
        raise ValueError(f"no run directory (with config.json and evaluations) under {root}{why}")
    report = summarize(group_runs(runs), n_boot=n_boot, seed=seed, thresholds=thresholds)
    report["dir"] = str(root)
    report["skipped"] = skipped
    out.mkdir(parents=True, exist_ok=True)
    report["plots"] = [str(p) for p in plot_curves(report, out / "plots")] if plots else []
    videos = [v for run in runs for v in sorted(run.path.iterdir()) if v.suffix in rundir.VIDEO_SUFFIXES]
    report["videos"] = [os.path.relpath(v, out) for v in videos]
    markdown = to_markdown(report, title=str(root))
    (out / "report.md").write_text(markdown)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report, markdown
