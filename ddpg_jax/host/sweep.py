"""Sweeps: seeds × a grid of hyperparameters as vmapped compiled programs; and resuming runs and sweeps.

Grid keys that are traced (`HParams`: learning rates, τ, γ, noise, weight decay, …) and the seeds
become one run axis of one compiled program. Keys of the static `Config` or `MBConfig` (shapes,
loop lengths, program switches) change the program: each of their combinations is a separate
compile, run one after another, each still vmapped over its seeds and traced values. The run axis
is split into groups that fit in memory (`host.memory`) and, with several devices, sharded over
them (`host.driver`) — over several processes too (`host.distributed`): then process 0 writes the
plan (sweep.json, every run's config.json) and index.json, each process the records of its own runs.
The sweep directory's layout is `host.rundir`'s.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax

from ddpg_jax.config import Config, ConfigError, MBConfig, validate
from ddpg_jax.host import distributed, driver, memory, rundir
from ddpg_jax.host.checkpoint import has_checkpoint, latest_env_steps
from ddpg_jax.host.overrides import apply_sets, combos, label_of, parse_grid, split_static
from ddpg_jax.host.presets import make_preset
from ddpg_jax.train import episode_length


def run_sweep(
    *,
    env: str,
    algo: str,
    preset: str,
    seeds: int,
    out: str | Path,
    grid: list[str] = (),
    sets: list[str] = (),
    model_based: bool = False,
    overwrite: bool = False,
    memory_limit_gb: float | None = None,
    progress: bool = True,
    program_cache: bool = True,
    record: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run seeds 0 … seeds-1 of every grid point; returns {dir, runs, groups, index}.

    Every program is built (and so validated) and every group planned before the directory is
    touched or anything compiles; sweep.json holds the whole plan before the first group runs, so
    that `resume` finishes every group of a sweep stopped anywhere. `record` (e.g. the command's
    arguments) is kept in sweep.json as `args`.
    """
    if seeds < 1:
        raise ConfigError(f"--seeds={seeds}; must be >= 1")
    base_cfg, base_hp = make_preset(preset, env, algo)
    base_cfg, base_hp, base_mb = apply_sets(
        base_cfg, base_hp, MBConfig() if model_based else None, list(sets)
    )
    static, traced = parse_grid(list(grid), base_cfg, base_mb)
    plan = []
    for s_point in combos(static):
        cfg_point, mb_point = split_static(s_point)
        cfg = dataclasses.replace(base_cfg, **cfg_point)
        mb = dataclasses.replace(base_mb, **mb_point) if base_mb is not None else None
        if cfg.noise_sigma_range is not None and "noise_sigma" in traced:
            raise ConfigError("--grid noise_sigma has no effect with noise_sigma_max > 0 (per-env σ)")
        points = []
        for t_point in combos(traced):
            hp = base_hp._replace(**t_point)
            validate(cfg, hp)
            points.append((t_point, hp))
        env_ = driver.load_task(cfg, program_cache=program_cache)
        cfg = cfg.resolved(jax.default_backend(), episode_length(cfg, env_))  # what config.json records
        trainer = driver.build_trainer(cfg, env_, mb)
        sizes = _group_sizes(cfg, mb, env_, trainer, points[0][1], len(points) * seeds, memory_limit_gb)
        plan.append((s_point, cfg, mb, points, env_, sizes))
    main = distributed.is_main()
    if not overwrite and Path(out).exists() and any(Path(out).iterdir()):  # every process refuses alike
        raise ConfigError(f"{out} already holds a run; pass --overwrite to replace it")
    if main:
        driver.prepare_dir(out, overwrite=overwrite)
    distributed.barrier("sweep directory")
    out = Path(out)
    versions = driver.versions()
    groups = []  # (record, cfg, mb, env, members): every group of every static point, planned up front
    for s_point, cfg, mb, points, env_, sizes in plan:
        runs = []
        for t_point, hp in points:
            point = {**s_point, **t_point}
            label = label_of(point)
            for seed in range(seeds):
                spec = driver.RunSpec(seed=seed, hp=hp, out=rundir.run_dir_of(out, label, seed))
                if main:
                    spec.out.mkdir(parents=True)
                    sweep = {"label": label, "point": point}
                    rundir.write_config(
                        spec.out, cfg, hp, seed, mb=mb, sweep=sweep, versions=versions, spec=env_.spec
                    )
                runs.append(spec)
        start = 0
        for size in sizes:
            members = runs[start : start + size]
            start += size
            record_ = {
                "id": f"g{len(groups)}",
                "static": s_point,
                "config": cfg.to_dict(),
                "width": max(sizes),
                "runs": [str(r.out.relative_to(out)) for r in members],
            }
            groups.append((record_, cfg, mb, env_, members))
    if main:  # the whole plan, before any group runs: a sweep stopped anywhere resumes every group
        rundir.write_sweep(out, {"args": record or {}, "groups": [g[0] for g in groups]})
    distributed.barrier("run directories")
    _check_shared(out, [r for g in groups for r in g[4]], rundir.CONFIG)  # all see what process 0 wrote
    index = []
    for group, cfg, mb, env_, members in groups:
        summaries = _drive_group(out, group, cfg, env_, members, mb, False, progress, program_cache)
        index += [_entry(out, r, s) for r, s in zip(members, summaries, strict=True)]
        if main:
            rundir.write_index(out, index)
    return {"dir": str(out), "runs": len(index), "groups": len(groups), "index": index}


def _group_sizes(
    cfg: Config, mb: MBConfig | None, env: Any, trainer: Any, hp: Any, runs: int, limit_gb: float | None
) -> list[int]:
    """How `runs` runs of one static point split into groups that fit the memory (`host.memory`):
    the least of every process's (a device's, or the host's on CPU), as much on each."""
    per_run = memory.bytes_per_run(cfg, env.spec.obs_dim, env.spec.act_dim, episode_length(cfg, env))
    if mb is not None:  # B, B_old, the model, R_f and the NN's data ring on top of the plain carry
        per_run += memory.carry_bytes(trainer, hp) - memory.carry_bytes(driver.build_trainer(cfg, env), hp)
    available = distributed.least(memory.available_bytes(limit_gb)) * jax.process_count()
    devices = len(jax.devices())  # every process's
    return memory.group_sizes(runs, per_run, available, devices, driver.min_runs_per_device())


def _drive_group(
    root: Path,
    group: dict[str, Any],
    cfg: Config,
    env: Any,
    runs: list[driver.RunSpec],
    mb: MBConfig | None,
    resume: bool,
    progress: bool,
    program_cache: bool,
) -> list[dict[str, Any]]:
    """Run (or resume) one group as one vmapped program; every process then checks that it sees
    every run's summary. Returns the runs' summaries."""
    summaries, _ = driver.drive(
        cfg,
        env,
        runs,
        rundir.group_dir(root, group["id"]),
        mb=mb,
        resume=resume,
        progress=progress,
        pad_to=group["width"],
        program_cache=program_cache,
    )
    distributed.barrier("group done")
    _check_shared(root, runs, rundir.SUMMARY)  # every process sees what the others wrote
    return summaries


def _entry(root: Path, run: driver.RunSpec, summary: dict[str, Any]) -> dict[str, Any]:
    """A run's line of index.json."""
    return {
        "label": run.out.parent.name,
        "seed": run.seed,
        "dir": str(run.out.relative_to(root)),
        "summary": summary,
    }


def _check_shared(out: Path, runs: list[driver.RunSpec], name: str) -> None:
    """Every process must see every run's `name` (config.json: process 0 wrote it; summary.json: the
    run's own process did): the sweep directory has to be on a file system they all share. Raises
    `ConfigError` on every process together (no-op for a sweep of one process)."""
    if not distributed.multi():
        return
    blind = distributed.all_agree(all((r.out / name).exists() for r in runs))
    if blind:
        raise ConfigError(
            f"process(es) {blind} cannot see the {name} files of runs other processes wrote in {out}: "
            "the sweep directory must be on a file system every process shares"
        )


# Resume ------------------------------------------------------------------------------------------


def _check_total(ckpt_dir: Path, cfg: Config, total_steps: int | None) -> Config:
    """The config to resume with: `total_steps` when it is given. Refuses (exit 2, before anything
    is written) a total below the env steps the last checkpoint in `ckpt_dir` already holds."""
    if total_steps is None:
        return cfg
    if total_steps < 1:
        raise ConfigError(f"--total-steps={total_steps}; must be >= 1")
    wanted = dataclasses.replace(cfg, total_steps=total_steps)
    done = latest_env_steps(ckpt_dir)
    reach = (
        wanted.warmup_iterations * wanted.num_envs
        + wanted.num_chunks * wanted.steps_per_chunk * wanted.num_envs
    )
    if done is not None and reach < done:
        raise ConfigError(
            f"--total-steps={total_steps} is fewer than the {done} env steps the checkpoint in {ckpt_dir} "
            "holds; resume continues a run, it cannot shorten one"
        )
    return wanted


def resume(
    root: str | Path, *, total_steps: int | None = None, progress: bool = True, program_cache: bool = True
) -> dict[str, Any]:
    """Continue a run or a sweep from its last checkpoint(s), optionally to a new total.

    Returns {"sweep": bool, "summaries": [...] (one per run)}; a sweep's index.json is rewritten.
    """
    root = Path(root)
    if rundir.is_sweep_dir(root):
        return _resume_sweep(root, total_steps, progress, program_cache)
    if distributed.multi():
        raise ConfigError(f"{root} is a run of `train`: only a sweep resumes over several processes")
    if not (root / rundir.CONFIG).exists():
        raise ConfigError(f"{root} is neither a run nor a sweep directory (no config.json / sweep.json)")
    if not has_checkpoint(root):
        raise ConfigError(f"{root} holds no checkpoint to resume from")
    rec = rundir.read_config(root)
    cfg = _check_total(root, rec.cfg, total_steps)
    if cfg is not rec.cfg:
        rundir.set_total_steps(root, cfg.total_steps)
    result = driver.train_run(
        cfg,
        rec.hp,
        seed=rec.seed,
        out=root,
        resume=True,
        progress=progress,
        mb=rec.mb,
        program_cache=program_cache,
    )
    return {"sweep": False, "summaries": [result.summary]}


def _resume_sweep(root: Path, total_steps: int | None, progress: bool, program_cache: bool) -> dict[str, Any]:
    """Resume every group of the sweep's plan from its last checkpoint; a group that never saved
    one (the sweep stopped before it began) starts from the beginning."""
    record = rundir.read_sweep(root)
    planned = []
    for group in record["groups"]:  # check every group before any resumes
        recs = [rundir.read_config(root / rel) for rel in group["runs"]]
        gdir = rundir.group_dir(root, group["id"])
        cfg = _check_total(gdir, recs[0].cfg, total_steps)
        validate(cfg, recs[0].hp)
        planned.append((group, recs, cfg, has_checkpoint(gdir)))
    if not any(started for *_, started in planned):
        raise ConfigError(f"{root} holds no checkpoint to resume from (no group of the sweep began)")
    main = distributed.is_main()
    index = {entry["dir"]: entry for entry in rundir.read_index(root)}
    summaries = []
    for group, recs, cfg, started in planned:
        if main:
            for rel in group["runs"]:
                if cfg.total_steps != recs[0].cfg.total_steps:
                    rundir.set_total_steps(root / rel, cfg.total_steps)
                if not started:
                    rundir.truncate_metrics(root / rel, -1)  # nothing was logged before its first save
        distributed.barrier("group records")
        runs = [driver.RunSpec(r.seed, r.hp, root / rel) for r, rel in zip(recs, group["runs"], strict=True)]
        env = driver.load_task(cfg, program_cache=program_cache)
        group_summaries = _drive_group(
            root, group, cfg, env, runs, recs[0].mb, started, progress, program_cache
        )
        for run, s in zip(runs, group_summaries, strict=True):
            index[str(run.out.relative_to(root))] = _entry(root, run, s)
        summaries += group_summaries
        if main:
            rundir.write_index(root, list(index.values()))
    return {"sweep": True, "summaries": summaries}
