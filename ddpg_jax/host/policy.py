"""A trained policy without its environment: `load_policy(run_dir)` and `export_policy(run_dir, out)`.

`load_policy` restores only the agent's part of the run's last checkpoint (orbax's partial restore)
onto the abstract agent state built from the run's recorded sizes: no environment is built and no
physics is traced, so it takes seconds whatever the task. (A run recorded before its config.json
held the task's sizes loads the task once to read them, and traces nothing either.)

`export_policy` writes a self-contained policy, readable without this package:

    policy.json   format, algorithm, task, obs_dim, act_dim, the observation's dtype and image
                  shape (uint8 frames [H, W, 3F] for a pixel run, with its encoder), the actor's architecture
                  (μ(s) = tanh(mlp(s)): hidden widths, ReLU, normalisation), the checkpoint's step,
                  and the observation normalisation: null, or the running mean and variance and
                  x̂ = clip((x − mean)/√(var + eps), ±clip) applied before the MLP (`Config.obs_norm`)
    policy.npz    the actor's variables, one array per "/"-joined path (params/dense_0/kernel, …)
    policy.jax    the policy obs [B, O] -> action [B, A] as a serialised `jax.export` artifact, B
                  symbolic: `jax.export.deserialize(open(path, "rb").read()).call(obs)` with jax alone
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax import agents, normalizer
from ddpg_jax.host import driver, rundir
from ddpg_jax.host.checkpoint import Checkpointer, locate
from ddpg_jax.types import Agent

POLICY_FORMAT = "ddpg-jax/policy/1"


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity, as `jax.jit` needs of a callable
class Policy:
    """A run's deterministic policy: `policy(obs [..., O]) -> action [..., A]` in [-1, 1]; jittable."""

    agent: Agent
    state: Any  # the agent's state, leaves without a run axis
    obs_dim: int
    act_dim: int
    step: int  # env steps of the checkpoint it came from
    record: rundir.RunRecord

    def __call__(self, obs: jax.Array) -> jax.Array:
        return self.agent.policy(self.state, obs)


def load_policy(run_dir: str | Path, spec: Any = None) -> Policy:
    """The deterministic policy of a run's last checkpoint (a run of `train`, or one run of a sweep).

    `spec` (the task's `EnvSpec`) is needed only for runs whose config.json predates its "spec"."""
    ckpt_dir, records, index = locate(Path(run_dir))
    rec = records[index]
    agent = agents.for_config(rec.cfg)
    obs_dim, act_dim = (spec.obs_dim, spec.act_dim) if spec is not None else _sizes(Path(run_dir), rec)
    spec = _Spec(obs_dim, act_dim)
    keys = jnp.stack([jax.random.key(r.seed) for r in records])
    hps = jax.tree.map(lambda *v: jnp.asarray(np.array(v, np.float32)), *(r.hp for r in records))

    def abstract_of(width: int) -> Any:
        idx = np.minimum(np.arange(width), len(records) - 1)
        return jax.eval_shape(
            jax.vmap(lambda k, h: agent.init(k, spec, agent.configure(rec.cfg), h)),
            keys[idx],
            jax.tree.map(lambda x: x[idx], hps),
        )

    ckpt = Checkpointer(ckpt_dir, keep=rec.cfg.keep_checkpoints)
    try:
        width = ckpt.stored_width() or len(records)
        state = ckpt.restore_field("agent", abstract_of(width))
        step = ckpt.latest_step()
    finally:
        ckpt.close()
    return Policy(agent, jax.tree.map(lambda x: x[index], state), obs_dim, act_dim, step, rec)


class _Spec(NamedTuple):
    obs_dim: int
    act_dim: int


def _sizes(run_dir: Path, rec: rundir.RunRecord) -> tuple[int, int]:
    sizes = rundir.read_config_record(run_dir).get("spec")
    if sizes is not None:
        return int(sizes["obs_dim"]), int(sizes["act_dim"])
    spec = driver.make_env(rec.cfg).spec  # recorded before config.json held its sizes: ask the task
    return spec.obs_dim, spec.act_dim


def export_policy(run_dir: str | Path, out: str | Path) -> dict[str, Any]:
    """Write policy.json, policy.npz and policy.jax (module docstring) to `out`; returns the JSON."""
    policy = load_policy(run_dir)
    actor, variables = policy.agent.actor(policy.state)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    flat = jax.tree_util.tree_flatten_with_path(variables)[0]
    arrays = {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v) for path, v in flat}
    np.savez(out / "policy.npz", **arrays)
    cfg = policy.record.cfg
    obs_dtype = jnp.uint8 if cfg.pixels else jnp.float32  # a pixel policy reads the stacked frames
    obs = jax.ShapeDtypeStruct(jax.export.symbolic_shape(f"b, {policy.obs_dim}"), obs_dtype)
    exported = jax.export.export(jax.jit(policy), platforms=_platforms())(obs)
    (out / "policy.jax").write_bytes(exported.serialize())
    rec = policy.record
    info = {
        "format": POLICY_FORMAT,
        "algo": rec.cfg.algo,
        "env": rec.cfg.env,
        "seed": rec.seed,
        "checkpoint_step": policy.step,
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "actor": {
            "function": "action = tanh(mlp(obs)); mlp: [norm_in] (dense_i -> norm_i -> relu)* -> out",
            "hidden": list(actor.hidden),
            "activation": "relu",
            "output": "tanh",
            "norm": actor.norm,
            "matmul": "bfloat16 inputs, float32 accumulation" if actor.bf16 else "float32",
        },
        "observation_normalization": _obs_norm(actor, variables),
        "observation": {
            "dtype": jnp.dtype(obs_dtype).name,
            "image_shape": list(cfg.image_shape) or None,  # obs [O] = frames [H, W, 3F] flattened
            "encoder": "3 × (3×3 VALID conv, 32 filters, ReLU), strides 2, 1, 1; pixels / 255"
            if cfg.pixels
            else None,
        },
        "action_bounds": [-1.0, 1.0],
        "npz": "policy.npz",
        "jax_export": "policy.jax",
        "platforms": list(exported.platforms),
    }
    rundir.write_json(out / "policy.json", info)
    return info


def _obs_norm(actor: Any, variables: dict) -> dict[str, Any] | None:
    """policy.json's description of the observation normalisation (the npz holds it too)."""
    if not getattr(actor, "obs_norm", False):
        return None
    stats = variables["obs_norm"]
    return {
        "function": "clip((obs - mean) / sqrt(var + eps), -clip, clip)",
        "mean": np.asarray(stats["mean"]).tolist(),
        "var": np.asarray(stats["var"]).tolist(),
        "eps": normalizer.EPS,
        "clip": normalizer.CLIP,
    }


def _platforms() -> tuple[str, ...]:
    """Lower for the CPU and CUDA both where this jax can, so one artifact runs on either."""
    try:
        jax.export.export(jax.jit(jnp.sin), platforms=("cpu", "cuda"))(jnp.zeros(1))
        return ("cpu", "cuda")
    except Exception:  # noqa: BLE001 - a jax without the CUDA lowering: this platform's alone
        return (jax.default_backend(),)
