"""Checkpoints written before the loop had plug-ins (carry format 1: `TrainState` without `ext`, and
model-based NAF's `MBTrainState` with its state in `mb`) restore leaf for leaf, evaluate and resume.

tests/data/legacy_v1 holds two run directories written by the code before that change (commit
e278f23, CPU): a DDPG run on the probe task "obs" (768 env steps) and a model-based NAF run with
iLQG exploration on the linear test task (480 env steps).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from probes import Probe
from test_imagination import linear_env

import ddpg_jax.host.driver
from ddpg_jax import cli
from ddpg_jax.host import evaluate, rundir
from ddpg_jax.host.checkpoint import Checkpointer

LEGACY = Path(__file__).with_name("data") / "legacy_v1"
ENVS = {"plain": lambda: Probe("obs"), "mb": lambda: linear_env(10)}


@pytest.fixture(params=sorted(ENVS))
def legacy(request, tmp_path, monkeypatch):
    env = ENVS[request.param]()
    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: env)
    run = tmp_path / request.param
    shutil.copytree(LEGACY / request.param, run)
    return request.param, run


def names(path) -> tuple[str, ...]:
    """A pytree key path as plain names, whatever the container (attribute, dict key, index)."""
    return tuple(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path)


def raw_leaves(run: Path) -> dict[tuple[str, ...], np.ndarray]:
    """The stored carry as orbax has it on disk, restored without a target: {names: array}."""
    step = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    with ocp.CheckpointManager(run / "checkpoints") as manager:
        tree = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    return {names(p): np.asarray(data(v)) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def data(x):
    return jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x


def test_format_1_carry_restores_leaf_for_leaf(legacy):
    name, run = legacy
    rec = rundir.read_config(run)
    assert (rec.mb is not None) == (name == "mb")
    if name == "mb":  # format 1 kept the NN model's step size among the static options
        assert rec.hp.mb_nn_lr == 1e-3
    trainer = ddpg_jax.host.driver.build_trainer(rec.cfg, ENVS[name](), rec.mb)
    keys = jnp.stack([jax.random.key(rec.seed)] * 2)  # stored two runs wide: the CPU program's width
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, ddpg_jax.host.driver.stack_hparams([rec.hp] * 2))
    ckpt = Checkpointer(run)
    state, meta = ckpt.restore(abstract)
    ckpt.close()
    assert "format" not in meta and meta["chunks_done"] >= 1
    assert (state.ext is None) == (name == "plain")
    raw = raw_leaves(run)
    flat = jax.tree_util.tree_flatten_with_path(state)[0]
    assert len(flat) == len(raw)
    for path, leaf in flat:
        key = names(path)
        stored = raw[("mb", *key[1:]) if key[0] == "ext" else key]  # format 1 named it `mb`
        np.testing.assert_array_equal(np.asarray(data(leaf)), stored, err_msg=str(key))


def test_format_1_run_evaluates_and_resumes(legacy, capsys):
    name, run = legacy
    done = json.loads((run / "summary.json").read_text())["env_steps"]
    assert cli.main(["eval", str(run), "--episodes", "4"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["checkpoint_step"] == done and result["episodes"] == 4
    if name == "plain":  # probe "obs": reward = obs = ±1 on its one step, whatever the action
        assert set(evaluate.evaluate_run(run, 6, 0)["returns"]) <= {-1.0, 1.0}
    cfg = rundir.read_config(run).cfg
    more = done + 2 * cfg.steps_per_chunk * cfg.num_envs
    assert cli.main(["resume", str(run), "--total-steps", str(more), "--no-progress"]) == 0
    capsys.readouterr()
    assert json.loads((run / "summary.json").read_text())["env_steps"] == more
    assert rundir.read_metrics(run)[-1]["step"] == more
    # what it wrote now is format 2: the plug-in's state under `ext` (None for a plain run)
    ckpt = Checkpointer(run)
    stored = ckpt._stored_names(ckpt.latest_step())
    ckpt.close()
    assert "ext" in stored and "mb" not in stored


def test_a_checkpoint_saved_mid_run_is_the_carry_of_its_chunk(tmp_path):
    """`drive` saves asynchronously and donates the carry to the next chunk as soon as `save`
    returns: the checkpoint after chunk 1 of a 3-chunk run is, bit for bit, the final carry of the
    same run stopped after chunk 1 (CPU)."""
    from test_train import probe_cfg

    from ddpg_jax.host.driver import RunSpec, drive

    cfg, hp = probe_cfg(eval_every=128, checkpoint_every=1, keep_checkpoints=5)
    hp = type(hp)(**{k: float(v) for k, v in hp._asdict().items()})
    states = {}
    for chunks in (1, 3):  # 256 env steps of warm-up, then chunks of 128
        spec = RunSpec(0, hp, tmp_path / str(chunks) / "run")
        spec.out.mkdir(parents=True)
        run_cfg = dataclasses.replace(cfg, total_steps=256 + chunks * 128)
        kw = dict(progress=False, plots=False)
        _, states[chunks] = drive(run_cfg, Probe("obs"), [spec], tmp_path / str(chunks), **kw)
    ckpt = Checkpointer(tmp_path / "3")
    steps = sorted(int(p.name) for p in ckpt.directory.iterdir() if p.name.isdigit())
    assert steps == [256, 384, 512, 640]  # after the warm-up, then after each chunk
    mid, meta = ckpt.restore(jax.eval_shape(lambda: states[1]), step=384)
    ckpt.close()
    assert meta["chunks_done"] == 1
    assert int(states[3].iteration[0]) > int(mid.iteration[0]) == int(states[1].iteration[0])
    one, restored = jax.tree.leaves(states[1]), jax.tree.leaves(mid)
    assert len(one) == len(restored)
    for a, b in zip(one, restored, strict=True):
        np.testing.assert_array_equal(np.asarray(data(a)), np.asarray(data(b)))


def test_an_interrupt_while_the_chunk_compiles_keeps_the_first_checkpoint(tmp_path, monkeypatch):
    """Init and the warm-up run, and the first checkpoint is saved (asynchronously), while the chunk
    may still compile; Ctrl-C in that wait (`Programs.ready`) still lets the save finish: the run
    resumes from it to the same carry as a run never stopped (CPU)."""
    from test_train import probe_cfg

    from ddpg_jax.host import programs
    from ddpg_jax.host.driver import RunSpec, drive

    cfg, hp = probe_cfg(eval_every=128, checkpoint_every=1)
    hp = type(hp)(**{k: float(v) for k, v in hp._asdict().items()})
    cfg = dataclasses.replace(cfg, total_steps=256 + 128)
    build = programs.build

    def interrupted(*args, **kw):
        def ready():
            raise KeyboardInterrupt

        return build(*args, **kw)._replace(ready=ready)

    kw = dict(progress=False, plots=False)
    runs = {name: RunSpec(0, hp, tmp_path / name / "run") for name in ("stopped", "whole")}
    for spec in runs.values():
        spec.out.mkdir(parents=True)
    monkeypatch.setattr(programs, "build", interrupted)
    with pytest.raises(KeyboardInterrupt):
        drive(cfg, Probe("obs"), [runs["stopped"]], tmp_path / "stopped", **kw)
    monkeypatch.setattr(programs, "build", build)
    ckpt = Checkpointer(tmp_path / "stopped")
    assert sorted(p.name for p in ckpt.directory.iterdir() if p.name.isdigit()) == ["256"]  # whole
    ckpt.close()
    _, resumed = drive(cfg, Probe("obs"), [runs["stopped"]], tmp_path / "stopped", resume=True, **kw)
    _, whole = drive(cfg, Probe("obs"), [runs["whole"]], tmp_path / "whole", **kw)
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(whole), strict=True):
        np.testing.assert_array_equal(np.asarray(data(a)), np.asarray(data(b)))
