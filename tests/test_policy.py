"""A trained policy without its environment: `load_policy` and `ddpg-jax export` (`host.policy`)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from probes import Probe
from test_sweep import SMALL

import ddpg_jax
import ddpg_jax.host.driver
import envs
from ddpg_jax import cli
from ddpg_jax.host import policy as policy_mod
from ddpg_jax.host.checkpoint import Checkpointer, locate


@pytest.fixture(scope="module", params=["ddpg", "naf"])
def trained(request, tmp_path_factory):
    """A short run per agent (batch norm on, so its statistics must come along), on a probe."""
    out = tmp_path_factory.mktemp(request.param) / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: Probe("bandit", act_dim=2, target=0.3))
    items = [x for x in SMALL if x != "norm=none"] + ["norm=batch", "total_steps=768"]
    sets = [flag for item in items for flag in ("--set", item)]
    argv = ["train", "--env", "probe", "--algo", request.param, "--out", str(out), "--no-progress", *sets]
    assert cli.main(argv) == 0
    mp.undo()
    return request.param, out


def data(x):
    return np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)


def run_policy(run_dir):
    """The run's own agent state from the whole carry, as training left it (the reference)."""
    ckpt_dir, records, index = locate(run_dir)
    rec = records[index]
    trainer = ddpg_jax.host.driver.build_trainer(rec.cfg, Probe("bandit", act_dim=2, target=0.3))
    keys = jnp.stack([jax.random.key(rec.seed)] * 2)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, ddpg_jax.host.driver.stack_hparams([rec.hp] * 2))
    ckpt = Checkpointer(ckpt_dir)
    state, _ = ckpt.restore(abstract)
    ckpt.close()
    return trainer.agent, jax.tree.map(lambda x: x[index], state.agent)


def test_load_policy_needs_no_env_and_acts_as_the_run(trained, monkeypatch):
    algo, run = trained

    def no_env(*args, **kwargs):
        raise AssertionError("load_policy built an environment")

    monkeypatch.setattr(envs, "make", no_env)
    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", no_env)
    pi = ddpg_jax.load_policy(run)
    assert (pi.obs_dim, pi.act_dim, pi.agent.name) == (1, 2, "naf" if algo == "naf" else "ddpg")
    monkeypatch.undo()
    agent, state = run_policy(run)
    for a, b in zip(jax.tree.leaves(pi.state), jax.tree.leaves(state), strict=True):  # the same leaves
        np.testing.assert_array_equal(data(a), data(b))
    obs = jax.random.uniform(jax.random.key(3), (64, 1), minval=-2.0, maxval=2.0)
    expected = np.asarray(jax.jit(agent.policy)(state, obs))
    np.testing.assert_array_equal(np.asarray(pi(obs)), np.asarray(agent.policy(state, obs)))
    np.testing.assert_allclose(np.asarray(jax.jit(pi)(obs)), expected, atol=1e-6)  # jit: its own rounding
    assert np.abs(expected).max() <= 1.0 and np.std(expected) > 0  # a real, obs-dependent policy
    actor, variables = pi.agent.actor(pi.state)  # the actor network is the policy
    np.testing.assert_allclose(np.asarray(actor.apply(variables, obs)), expected, atol=1e-6)


def test_export_is_self_contained(trained, tmp_path, capsys):
    algo, run = trained
    out = tmp_path / "exported"
    assert cli.main(["export", str(run), "--out", str(out)]) == 0
    assert "policy.jax" in capsys.readouterr().out
    info = json.loads((out / "policy.json").read_text())
    assert info["format"] == policy_mod.POLICY_FORMAT and info["algo"] == algo
    assert (info["obs_dim"], info["act_dim"], info["actor"]["norm"]) == (1, 2, "batch")
    obs = np.random.default_rng(0).uniform(-2, 2, (16, 1)).astype(np.float32)
    expected = np.asarray(ddpg_jax.load_policy(run)(jnp.asarray(obs)))
    # 1. the jax.export artifact, with jax alone (any batch size: it is symbolic)
    exported = jax.export.deserialize(bytearray((out / "policy.jax").read_bytes()))
    np.testing.assert_allclose(np.asarray(exported.call(jnp.asarray(obs))), expected, atol=1e-6)
    assert np.asarray(exported.call(jnp.asarray(obs[:3]))).shape == (3, 2)
    # 2. the weights and the JSON, with numpy alone: tanh(mlp(obs)) as policy.json describes it
    w = dict(np.load(out / "policy.npz"))
    np.testing.assert_allclose(numpy_actor(w, info, obs), expected, atol=1e-5)


def numpy_actor(w: dict, info: dict, x: np.ndarray) -> np.ndarray:
    """policy.json's function with batch norm in inference mode (running statistics, eps 1e-5)."""

    def bn(x, name):
        mean, var = w[f"batch_stats/{name}/mean"], w[f"batch_stats/{name}/var"]
        return (x - mean) / np.sqrt(var + 1e-5) * w[f"params/{name}/scale"] + w[f"params/{name}/bias"]

    x = bn(x, "bn_in")
    for i in range(len(info["actor"]["hidden"])):
        x = x @ w[f"params/dense_{i}/kernel"] + w[f"params/dense_{i}/bias"]
        x = np.maximum(bn(x, f"norm_{i}"), 0.0)
    return np.tanh(x @ w["params/out/kernel"] + w["params/out/bias"])
