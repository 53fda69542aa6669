"""Sweeps over several processes (and machines) on JAX's multi-controller runtime (issue #21).

Every process runs the same `ddpg-jax sweep` (or `resume`) command. `initialize` joins them into one
JAX runtime (`jax.distributed.initialize`: process 0 hosts the coordinator at HOST:PORT), after
which `jax.devices()` lists every process's devices, the driver's mesh spans them all, and the
compiled programs run SPMD: each process computes the runs on its own devices. What the host does
per chunk is then split:

- every process receives every run's metrics (`gather`, an all-gather over the runs' axis), so each
  takes the same decisions (a non-finite run stops them all with exit 3);
- a process writes the records (config.json, metrics.jsonl, summary.json, plots) of the runs on its
  own devices only (`local_runs`), and process 0 the sweep's `sweep.json` and `index.json`;
- checkpoints are written by all of them together (orbax's multi-process checkpointing: each
  process its shards, process 0 the metadata) into the shared output directory.

Faults: the processes first meet in the sweep directory's parent (`rendezvous`), so one that never
comes makes the others fail after `join_timeout` seconds; one that dies makes the others' next
collective fail (the connection closes: after each chunk, or in orbax's barrier of a save); both
end the process with one line and exit code 1 (`DistributedError`), without waiting on the
runtime's shutdown barrier. Different arguments are refused at start (`check_same`, exit 2).

Without flags, a SLURM job step of several tasks (`srun`: `SLURM_STEP_NUM_TASKS` > 1) initialises
from SLURM's environment (JAX's own cluster detection); otherwise the process runs alone and
nothing here acts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from ddpg_jax.config import ConfigError


class DistributedError(RuntimeError):
    """A process of the sweep did not join or went away: one line, exit code 1."""


@dataclasses.dataclass
class ClusterArgs:
    """Flags of a sweep over several processes (all three, or none: then SLURM's environment)."""

    coordinator: str | None = None
    """HOST:PORT of process 0's coordinator (every process passes the same)."""
    num_processes: int | None = None
    """Processes in the sweep."""
    process_id: int | None = None
    """This process's index, 0 … num_processes-1 (0 hosts the coordinator and writes the index)."""
    join_timeout: float = 300.0
    """Seconds to wait for every process to join before giving up (exit 1)."""


def wanted(cluster: ClusterArgs | None) -> bool:
    """Whether `cluster` (or SLURM's environment) asks for more than one process."""
    given = cluster is not None and any(
        v is not None for v in (cluster.coordinator, cluster.num_processes, cluster.process_id)
    )
    return given or int(os.environ.get("SLURM_STEP_NUM_TASKS", "1")) > 1  # inside `srun` of several tasks


def initialize(
    cluster: ClusterArgs | None, shared: str | Path | None = None, record: dict[str, Any] | None = None
) -> bool:
    """Join the sweep's processes into one JAX runtime; False (nothing done) for a lone process.

    Must run before JAX's first computation. With `shared` (the sweep directory, on the file system
    every process shares), the processes first meet there (`rendezvous`), so that one that never
    comes is reported in one line rather than by the runtime, which aborts the waiting process.
    `record` (the command's arguments) must be the same on every process (`check_same`).
    Raises `ConfigError` for incomplete or inconsistent flags or different arguments,
    `DistributedError` when the processes do not all join within `join_timeout`."""
    if not wanted(cluster):
        return False
    cluster = cluster or ClusterArgs()
    flags = (cluster.coordinator, cluster.num_processes, cluster.process_id)
    if any(v is not None for v in flags) and None in flags:
        raise ConfigError("--coordinator, --num-processes and --process-id go together (or none: SLURM)")
    if cluster.num_processes is not None:
        if cluster.num_processes < 1 or not 0 <= cluster.process_id < cluster.num_processes:
            raise ConfigError(
                f"--process-id={cluster.process_id} must be in [0, --num-processes={cluster.num_processes})"
            )
        if ":" not in cluster.coordinator:
            raise ConfigError(f"--coordinator={cluster.coordinator!r}; expected HOST:PORT")
    met = None
    if shared is not None and cluster.num_processes is not None:
        met = rendezvous(Path(shared), cluster.process_id, cluster.num_processes, cluster.join_timeout)
    # CPU programs need collectives across processes too (gathering the metrics); the setting does
    # not touch accelerators, and must precede the backend's start, so it is made whatever runs.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=cluster.coordinator,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
            initialization_timeout=max(1, int(cluster.join_timeout)),
        )
    except Exception as err:  # noqa: BLE001 - the runtime's errors are many and long: one line
        raise DistributedError(f"the sweep's processes did not all join: {_first_line(err)}") from None
    if met is not None and jax.process_index() == 0:  # everyone is in: the meeting place can go
        shutil.rmtree(met, ignore_errors=True)
    if record is not None:  # before any work, so that every process refuses together
        skip = {"cluster", "no_progress"}  # this process's own, or presentation only
        check_same({k: v for k, v in record.items() if k not in skip})
    return True


def rendezvous(shared: Path, process_id: int, num_processes: int, timeout: float) -> Path:
    """Each process touches `<shared's parent>/.<name>.join/<id>` and waits until all of them have,
    within `timeout` seconds of its own start (older files are a previous launch's); returns that
    directory."""
    shared = shared.resolve()
    where = shared.parent / f".{shared.name}.join"
    where.mkdir(parents=True, exist_ok=True)
    start = time.time()
    (where / str(process_id)).write_text(str(os.getpid()))
    while True:
        seen = [p for p in range(num_processes) if _fresh(where / str(p), start - timeout)]
        if len(seen) == num_processes:
            return where
        if time.time() - start > timeout:
            missing = sorted(set(range(num_processes)) - set(seen))
            raise DistributedError(
                f"the sweep's processes did not all join within {timeout:.0f} s: process(es) {missing} "
                f"never reached {where} (same command and shared directory on every machine?)"
            )
        time.sleep(0.2)


def _fresh(path: Path, since: float) -> bool:
    try:
        return path.stat().st_mtime >= since
    except FileNotFoundError:
        return False


def multi() -> bool:
    """More than one process in this runtime (without starting a backend when none was joined)."""
    return jax.distributed.is_initialized() and jax.process_count() > 1


def is_main() -> bool:
    """Process 0: the one that writes the sweep's index."""
    return jax.process_index() == 0


def _collective(fn, *args, **kw) -> Any:
    """`fn(*args, **kw)`, a collective of every process; a peer gone is one `DistributedError`."""
    try:
        return fn(*args, **kw)
    except Exception as err:  # noqa: BLE001 - a peer died or hung up: the runtime's errors are long
        raise DistributedError(f"a process of the sweep went away: {_first_line(err)}") from None


def _every(x: np.ndarray) -> np.ndarray:
    """Every process's `x`, stacked [P, ...] (on every process)."""
    return np.asarray(_collective(multihost_utils.process_allgather, x))


def gather(tree: Any) -> Any:
    """Every leaf of `tree` (global arrays, run axis first) as a host numpy array on every process.

    Over several processes the leaves of each dtype travel together: they are joined on the device
    into one [R, Σ size/R] array (`_joined`), gathered in one collective and split again on the host."""
    if not multi():
        return jax.device_get(tree)
    leaves, treedef = jax.tree.flatten(tree)
    dtypes = sorted({str(x.dtype) for x in leaves})
    groups = [[i for i, x in enumerate(leaves) if str(x.dtype) == d] for d in dtypes]
    joined = _joined(tuple(tuple(leaves[i] for i in g) for g in groups))
    every = _collective(multihost_utils.process_allgather, joined, tiled=True)
    out: list[Any] = [None] * len(leaves)
    for group, host in zip(groups, every, strict=True):
        host, start = np.asarray(host), 0
        for i in group:
            size = int(np.prod(leaves[i].shape[1:], dtype=np.int64))
            out[i] = host[:, start : start + size].reshape(leaves[i].shape)
            start += size
    return jax.tree.unflatten(treedef, out)


@jax.jit
def _joined(groups: tuple[tuple[jax.Array, ...], ...]) -> tuple[jax.Array, ...]:
    """Each group of same-dtype leaves [R, ...] as one [R, K] array (the run axis keeps its sharding)."""
    return tuple(jnp.concatenate([x.reshape(x.shape[0], -1) for x in g], axis=1) for g in groups)


def barrier(name: str) -> None:
    """Wait until every process got here (no-op alone)."""
    if multi():
        _collective(multihost_utils.sync_global_devices, name)


def check_same(record: dict[str, Any]) -> None:
    """Refuse (exit 2) when the processes were started with different arguments: every process
    gathers the others' digest of `record` (JSON, sorted keys) and compares it with its own."""
    if not multi():
        return
    digest = hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).digest()
    mine = np.frombuffer(digest, np.uint8)
    every = _every(mine)  # [P, 32]
    differ = [p for p in range(every.shape[0]) if not np.array_equal(every[p], mine)]
    if differ:
        raise ConfigError(
            f"process {jax.process_index()} was started with other arguments than process(es) {differ}: "
            "every process of a sweep runs the same command"
        )


def all_agree(ok: bool) -> list[int]:
    """The processes for which `ok` is False (every process learns the same list)."""
    if not multi():
        return [] if ok else [0]
    every = _every(np.asarray([ok], np.int32))
    return [p for p in range(every.shape[0]) if not every[p].all()]


def least(value: int) -> int:
    """The smallest of every process's `value` (e.g. free memory: one plan for all of them)."""
    if not multi():
        return value
    mib = np.asarray([value // 2**20], np.int32)  # int32: JAX's default integers (x64 off)
    return int(np.min(_every(mib))) * 2**20


def local_runs(sharding: Any, width: int) -> list[int]:
    """Indices on the run axis (of `width`) held by this process's devices under `sharding`
    (all of them without one)."""
    if sharding is None or not multi():
        return list(range(width))
    held = sharding.addressable_devices_indices_map((width,))
    return sorted({i for idx in held.values() for i in range(width)[idx[0]]})


def put(tree: Any, sharding: Any) -> Any:
    """Host arrays (identical on every process) as global arrays under `sharding`. PRNG key arrays
    travel as their key data."""
    if sharding is None:
        return tree

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:  # already global (restored)
            return x if x.sharding.is_equivalent_to(sharding, x.ndim) else jax.device_put(x, sharding)
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(one, tree)


def call(fn, *args, known: tuple[type[BaseException], ...] = ()) -> Any:
    """`fn(*args)`; with several processes, an unexpected error (not one of `known`, which the
    caller reports) prints its traceback and ends this process at once (exit 1), so that the peers'
    next collective fails instead of waiting on it."""
    try:
        return fn(*args)
    except known:
        raise
    except Exception as err:
        if not multi():
            raise
        if any(sign in str(err) for sign in LOST_PEER):  # e.g. inside orbax's barrier of a save
            print(f"ddpg-jax: stopped: a process of the sweep went away: {_first_line(err)}", file=sys.stderr)
        else:
            traceback.print_exc()
        exit_now(1)


EXIT_GRACE_S = 3.0
LOST_PEER = ("Gloo", "Connection closed by peer", "Connection reset by peer", "coordination service")
"""What the runtime's errors say when a peer process is gone."""


def exit_now(code: int) -> None:
    """Leave without the runtime's shutdown barrier, which waits for peers that may be gone.
    Process 0 hosts the coordinator, whose end aborts the peers still running: it leaves last (a
    moment after the others, which fail alike when the error is everyone's)."""
    if multi() and is_main():
        time.sleep(EXIT_GRACE_S)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0][:300] if text else type(err).__name__
