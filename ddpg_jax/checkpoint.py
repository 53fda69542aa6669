"""Full-state checkpoints with orbax: the whole `TrainState` carry plus the config as JSON.

A checkpoint holds everything a run needs to continue bitwise-identically: actor, critic, targets,
optimiser states, batch-norm statistics, replay arrays and insert index, env and noise states,
keys and counters. Orbax writes each step to a temporary directory and renames it when complete,
so a process killed mid-save leaves the previous finalised step loadable. Nothing is pickled.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """Save/restore the carry under `run_dir/checkpoints/<step>`; keeps the last `keep`."""

    def __init__(self, run_dir: str | Path, keep: int = 3, *, asynchronous: bool = False):
        self.directory = Path(run_dir).resolve() / "checkpoints"
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=asynchronous
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        """Save `state` at `step` (the env-step count) with JSON metadata (host counters, config)."""
        self.manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        )

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        """Restore onto the structure of `abstract_state` (e.g. `jax.eval_shape(trainer.init, ...)`),
        on this machine's devices whatever machine wrote it (a GPU checkpoint restores on a CPU)."""
        step = self.manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no finalised checkpoint in {self.directory}")
        # Every leaf restores onto this process's first device unless the caller gave a sharding:
        # without one, orbax would rebuild the saving machine's topology (a GPU checkpoint then
        # fails to load on a CPU with "Topology mismatch").
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])

        def target_leaf(x):
            sharding = getattr(x, "sharding", None) or device
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

        target = jax.tree.map(target_leaf, abstract_state)
        out = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
        )
        return out["state"], dict(out["meta"])

    def stored_width(self, step: int | None = None) -> int | None:
        """The leading (run) axis of the carry stored at `step` (default: the latest), read from
        orbax's array metadata without restoring anything; None if there is no step or no metadata."""
        step = self.manager.latest_step() if step is None else step
        if step is None:
            return None
        try:
            tree = ocp.StandardCheckpointHandler().metadata(self.directory / str(step) / "state")
        except Exception:  # noqa: BLE001 - another orbax layout: restore_runs falls back to trying
            return None
        shapes = [
            leaf.shape
            for leaf in jax.tree.leaves(tree, is_leaf=lambda x: hasattr(x, "shape"))
            if getattr(leaf, "shape", None)
        ]
        return int(shapes[0][0]) if shapes else None

    def restore_runs(self, abstract_of, widths) -> tuple[Any, dict[str, Any], int]:
        """Restore a carry whose leading axis holds runs, at the width it was stored at: `abstract_of(w)`
        is the abstract carry of w runs, `widths` the widths that may be stored. A carry is written at
        its program's width (`run.program_width`: two runs per device at least on CPU, one on GPU), so
        a GPU run resumed on a CPU, or a run written before that padding, is stored at another width
        than the one asked for. The stored width (`stored_width`) is tried first, then the others in
        turn. Returns (state, meta, the width it was stored at); re-raises the first error if none
        fits."""
        stored = self.stored_width()
        order = sorted(dict.fromkeys(widths), key=lambda w: w != stored)  # stable: the stored one first
        errors = []
        for w in order:
            try:
                state, meta = self.restore(abstract_of(w))
                return state, meta, w
            except ValueError as err:  # orbax: "Requested shape ... is not compatible with the stored shape"
                errors.append(err)
        raise errors[0]

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def has_checkpoint(run_dir: str | Path) -> bool:
    directory = Path(run_dir) / "checkpoints"
    return directory.is_dir() and any(p.name.isdigit() for p in directory.iterdir())


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temporary file + rename) so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
