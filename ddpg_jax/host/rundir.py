"""The run directory: the one module that knows its files, and reads and writes them.

A run directory (`ddpg-jax train`, or one run of a sweep) holds

    config.json      everything needed to rerun: {"format", "config", "hparams", "seed", "versions",
                     "model_based" (MBConfig fields or null), "spec" (the task's obs_dim, act_dim,
                     episode_length, dt), ["sweep": {"label", "point"}]}
    metrics.jsonl    one object per chunk (CleanRL-style keys: step, charts/..., losses/..., eval/...)
    summary.json     final and best evaluation return, env steps, wall and compile seconds, device,
                     "timeline": epoch seconds where the start's phases ended (drive, set_up,
                     compiled, then initialized, warmed_up, checkpointed — or restored —,
                     first_chunk, first_evaluation)
    checkpoints/     orbax steps of the whole carry (`host.checkpoint`)
    plots/, tb/      learning curves and TensorBoard events

A sweep directory holds `sweep.json` (what was asked and how it was grouped: enough to resume),
`index.json` (one entry per run: label, seed, run directory, summary), the runs under
`runs/<label>/seed_<k>/`, and each group's carry under `groups/<g>/checkpoints/`.

Records written before formats were versioned (format 1) are read as well: a model-based run's
`nn_lr` option, static then, becomes the traced `HParams.mb_nn_lr`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ddpg_jax.config import MB_KEYS, Config, ConfigError, HParams, MBConfig

VIDEO_SUFFIXES = (".mp4", ".gif")  # videos in a run directory (`ddpg-jax video`, `train --video`)

CONFIG = "config.json"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
CHECKPOINTS = "checkpoints"
PLOTS = "plots"
TENSORBOARD = "tb"
SWEEP = "sweep.json"
INDEX = "index.json"
RUN_FORMAT = "ddpg-jax/run/2"
SKIP_DIRS = frozenset({CHECKPOINTS, TENSORBOARD, PLOTS})


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temporary file + rename) so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def read_json(path: str | Path) -> Any:
    """The JSON at `path`; a one-line `ConfigError` when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read {path}: {err}") from None


# config.json -----------------------------------------------------------------------------------


class RunRecord(NamedTuple):
    """What config.json says about a run, typed."""

    cfg: Config
    hp: HParams
    seed: int
    mb: MBConfig | None
    sweep: dict[str, Any] | None  # {"label", "point"} for a run of a sweep


def write_config(
    run_dir: Path,
    cfg: Config,
    hp: HParams,
    seed: int,
    *,
    mb: MBConfig | None = None,
    sweep: dict[str, Any] | None = None,
    versions: dict[str, str] | None = None,
    spec: Any = None,
) -> None:
    """config.json of a run; `spec` is the task's `EnvSpec` (its sizes let a policy load alone)."""
    record = {
        "format": RUN_FORMAT,
        "config": cfg.to_dict(),
        "hparams": hp.to_dict(),
        "seed": seed,
        "versions": versions or {},
        "model_based": mb.to_dict() if mb is not None else None,
    }
    if spec is not None:
        record["spec"] = {k: getattr(spec, k) for k in ("obs_dim", "act_dim", "episode_length", "dt")}
    if sweep is not None:
        record["sweep"] = sweep
    write_json(Path(run_dir) / CONFIG, record)


def read_config_record(run_dir: Path) -> dict[str, Any]:
    """config.json as written (a dict), for readers that only report on it."""
    return read_json(Path(run_dir) / CONFIG)


def read_config(run_dir: Path) -> RunRecord:
    """config.json as typed values; a one-line `ConfigError` for a record this version cannot run."""
    record = read_config_record(run_dir)
    try:
        cfg_dict = dict(record["config"])
        for k in ("actor_hidden", "critic_hidden"):
            cfg_dict[k] = tuple(cfg_dict[k])
        hp_dict = dict(record["hparams"])
        seed = int(record["seed"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{Path(run_dir) / CONFIG} lacks config / hparams / seed") from None
    mb_dict = record.get("model_based")
    mb = None
    if mb_dict is not None:
        mb_dict = dict(mb_dict)
        if "nn_lr" in mb_dict:  # format 1: the NN model's step size was static
            hp_dict.setdefault("mb_nn_lr", mb_dict.pop("nn_lr"))
        unknown = sorted(set(mb_dict) - set(MB_KEYS))
        if unknown:  # e.g. a run recorded before `policy_prob` became the traced HParams.mb_policy_prob
            raise ConfigError(
                f"model-based options {unknown} are not MBConfig fields (known: {', '.join(MB_KEYS)})"
            )
        mb = MBConfig(**mb_dict)
    unknown = sorted(set(cfg_dict) - {f.name for f in dataclasses.fields(Config)}) + sorted(
        set(hp_dict) - set(HParams._fields)
    )
    if unknown:
        raise ConfigError(f"{Path(run_dir) / CONFIG} names fields this version does not know: {unknown}")
    return RunRecord(Config(**cfg_dict), HParams(**hp_dict), seed, mb, record.get("sweep"))


def set_total_steps(run_dir: Path, total_steps: int) -> None:
    """Record a new total in config.json (the compiled program does not depend on it)."""
    record = read_config_record(run_dir)
    record["config"]["total_steps"] = total_steps
    write_json(Path(run_dir) / CONFIG, record)


# summary.json and metrics.jsonl -------------------------------------------------------------------


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    write_json(Path(run_dir) / SUMMARY, {"format": RUN_FORMAT, **summary})


def read_summary(run_dir: Path) -> dict[str, Any] | None:
    """summary.json, or None for a run that has not finished."""
    path = Path(run_dir) / SUMMARY
    return read_json(path) if path.is_file() else None


def truncate_metrics(run_dir: Path, max_step: int) -> None:
    """Drop log lines past the checkpoint being resumed from (they will be written again)."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return
    keep = []
    for text in path.read_text().splitlines():
        try:
            if json.loads(text)["step"] <= max_step:
                keep.append(text)
        except (json.JSONDecodeError, KeyError):
            continue  # a line cut short by a crash
    path.write_text("".join(t + "\n" for t in keep))


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """The metrics.jsonl objects in order, skipping a line cut short by a killed process."""
    path = Path(run_dir) / METRICS
    out = []
    if path.is_file():
        for text in path.read_text().splitlines():
            try:
                line = json.loads(text)
            except ValueError:
                continue
            if isinstance(line, dict):
                out.append(line)
    return out


def read_curve(run_dir: Path, key: str = "eval/episodic_return") -> tuple[np.ndarray, np.ndarray]:
    """(steps [N] int64, values [N]) of one metric, finite values only; the last line wins if a
    resumed run logged a step twice. An inline evaluation's eval/* values are placed at the step of
    the policy they evaluated (`eval/step`), not at the chunk that logged them."""
    by_step: dict[int, float] = {}
    for line in read_metrics(run_dir):
        value = line.get(key)
        step = line.get("eval/step", line.get("step")) if key.startswith("eval/") else line.get("step")
        if isinstance(value, int | float) and step is not None and np.isfinite(value):
            by_step[int(step)] = float(value)
    steps = np.array(sorted(by_step), dtype=np.int64)
    return steps, np.array([by_step[s] for s in steps.tolist()], dtype=np.float64)


def read_q_returns(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(q [N], disc [N]) pooled over every evaluation of the run: the critic's Q(s₀, μ(s₀)) and the
    observed discounted return of each evaluation episode (`eval/q_initial`,
    `eval/discounted_returns`; DDPG Fig. 3). The last line wins per step; non-finite pairs dropped."""
    by_step: dict[int, tuple[list, list]] = {}
    for line in read_metrics(run_dir):
        q, disc = line.get("eval/q_initial"), line.get("eval/discounted_returns")
        if "step" in line and isinstance(q, list) and isinstance(disc, list) and len(q) == len(disc):
            by_step[int(line["step"])] = (q, disc)
    steps = sorted(by_step)
    q = np.array([v for s in steps for v in by_step[s][0]], dtype=np.float64)
    disc = np.array([v for s in steps for v in by_step[s][1]], dtype=np.float64)
    keep = np.isfinite(q) & np.isfinite(disc)
    return q[keep], disc[keep]


# Finding runs ------------------------------------------------------------------------------------


def is_run_dir(path: Path) -> bool:
    """`path` holds a config.json with a "config" object."""
    cfg = Path(path) / CONFIG
    if not cfg.is_file():
        return False
    try:
        data = json.loads(cfg.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("config"), dict)


def find_runs(root: str | Path) -> list[Path]:
    """Run directories at or below `root` (sorted); a run directory's own subfolders are not searched."""
    root = Path(root)
    if is_run_dir(root):
        return [root]
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        here = Path(dirpath)
        if here != root and is_run_dir(here):
            found.append(here)
            dirnames[:] = []
            continue
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
    return sorted(found)


# Sweep directories -------------------------------------------------------------------------------


def is_sweep_dir(path: Path) -> bool:
    return (Path(path) / SWEEP).is_file()


def run_dir_of(sweep_dir: Path, label: str, seed: int) -> Path:
    return Path(sweep_dir) / "runs" / label / f"seed_{seed}"


def group_dir(sweep_dir: Path, group_id: str) -> Path:
    """Where group `group_id`'s vmapped carry is checkpointed."""
    return Path(sweep_dir) / "groups" / group_id


def write_sweep(sweep_dir: Path, record: dict[str, Any]) -> None:
    write_json(Path(sweep_dir) / SWEEP, {"format": RUN_FORMAT, **record})


def read_sweep(sweep_dir: Path) -> dict[str, Any]:
    return read_json(Path(sweep_dir) / SWEEP)


def write_index(sweep_dir: Path, index: list[dict[str, Any]]) -> None:
    write_json(Path(sweep_dir) / INDEX, index)


def read_index(sweep_dir: Path) -> list[dict[str, Any]]:
    path = Path(sweep_dir) / INDEX
    return read_json(path) if path.is_file() else []


def sweep_of(run_dir: Path) -> tuple[Path, dict[str, Any]] | None:
    """(sweep directory, its group record) of a run that belongs to a sweep, else None."""
    run_dir = Path(run_dir).resolve()
    for parent in run_dir.parents:
        if is_sweep_dir(parent):
            record = read_sweep(parent)
            rel = str(run_dir.relative_to(parent))
            for group in record.get("groups", []):
                if rel in group.get("runs", []):
                    return parent, group
            return None
    return None
