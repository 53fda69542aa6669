"""What the host does with a chunk's metrics: the non-finite guard, metrics.jsonl and TensorBoard
lines, and the progress bar; and the one-line status messages before it (`say`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ddpg_jax.host.rundir import METRICS, TENSORBOARD
from ddpg_jax.host.tensorboard import EventWriter


def say(line: str) -> None:
    """One status line on stderr (the progress bar's stream), so a long compile is never silent."""
    print(line, file=sys.stderr, flush=True)


class NonFiniteError(RuntimeError):
    """Raised when a chunk produced non-finite losses or parameters (exit code 3)."""


def to_host(metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics as Python floats (scalars) and lists (arrays)."""
    out = {}
    for k, v in jax.device_get(metrics).items():
        v = np.asarray(v)
        out[k] = v.tolist() if v.ndim else float(v)
    return out


def first_non_finite(metrics: dict[str, Any]) -> str | None:
    """Name of the first metric that is non-finite (or of the parameter health flag), else None."""
    if metrics.get("health/params_finite", 1.0) < 1.0:
        return "parameters (health/params_finite)"
    for k, v in metrics.items():
        if not np.all(np.isfinite(np.asarray(v, dtype=np.float64))):
            return k
    return None


def log_line(
    metrics: dict[str, Any], env_steps: int, sps: float, wall: float, last_return: float | None = None
) -> dict[str, Any]:
    """The metrics.jsonl object of one chunk, CleanRL-style keys (and model-based NAF's `mb/` counters);
    `wall` counts compile time too.

    `charts/episodic_return` is the mean return of the training episodes that ended in this chunk,
    or, when none did (long episodes, all envs in step: they end together once in many chunks), of
    those that ended last (`last_return`, the previous line's); `charts/episodes` says how many
    ended in this chunk (0: the value is carried)."""
    line: dict[str, Any] = {"step": env_steps, "charts/SPS": sps, "charts/wall_seconds": wall}
    episodes = metrics.get("charts/episodes", 0.0)
    line["charts/episodes"] = episodes
    if episodes > 0:
        line["charts/episodic_return"] = metrics["charts/episodic_return_sum"] / episodes
    elif last_return is not None:
        line["charts/episodic_return"] = last_return
    for k, v in metrics.items():
        if k.startswith(("losses/", "eval/", "mb/")) and k != "losses/actor_updated":
            line[k] = v
    return line


def evaluation_of(m: dict[str, Any], env_steps: int, num_envs: int) -> tuple[bool, int]:
    """(whether this chunk's metrics `m` hold an evaluation, the env step of the policy it
    evaluated). An inline evaluation (`ddpg_jax.inline_eval`) is there only in the chunk it ended
    in (`eval/fresh`), of the actor at `eval/iteration` (logged as `eval/step`, in env steps);
    elsewhere `m` loses its stale eval/* keys (and `eval/fresh` always goes). A separate
    evaluation is of the policy at the chunk's end."""
    if "eval/fresh" not in m:
        return True, env_steps
    fresh = bool(m.pop("eval/fresh") > 0)
    if not fresh:
        for k in [k for k in m if k.startswith("eval/")]:
            del m[k]
        return False, env_steps
    m["eval/step"] = int(m.pop("eval/iteration")) * num_envs
    return True, m["eval/step"]


class Logger:
    """metrics.jsonl (append, flushed every line) and TensorBoard scalars of one run directory."""

    def __init__(self, run_dir: Path, *, tensorboard: bool = True):
        self.last_return: float | None = None  # the last training-episode return written
        self.file = open(Path(run_dir) / METRICS, "a")  # noqa: SIM115 - closed in close()
        self.writer = EventWriter(Path(run_dir) / TENSORBOARD) if tensorboard else None

    def write(self, line: dict[str, Any]) -> None:
        self.last_return = line.get("charts/episodic_return", self.last_return)
        self.file.write(json.dumps(line) + "\n")
        self.file.flush()
        if self.writer is not None:
            scalars = {k: v for k, v in line.items() if k != "step" and isinstance(v, float)}
            self.writer.add_scalars(line["step"], scalars)

    def close(self) -> None:
        self.file.close()
        if self.writer is not None:
            self.writer.close()


def progress_bar(enabled: bool, total: int, initial: int, desc: str):
    """A tqdm bar over chunks on stderr, or None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="chunk", file=sys.stderr, dynamic_ncols=True)
