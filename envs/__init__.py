"""Task suite: one registry and one interface over Playground DM Control, Brax and own MJCF tasks.

    import envs
    env = envs.make("cartpole_swingup")          # or "playground/CheetahRun", "brax/hopper"
    s = env.reset(key); s = env.step(s, a)       # EnvState; vmappable, auto-resetting
    m = env.model                                # flat-state Model: init, dynamics, reward, observe

Importing this package loads no simulator; `names()` imports Playground and Brax, `make` loads.
"""

from envs.batched import Batched, batched
from envs.core import Env, EnvSpec, EnvState, Model, make_model
from envs.registry import SHORT_IDS, make, names, origin, register

__all__ = [
    "SHORT_IDS",
    "Batched",
    "Env",
    "EnvSpec",
    "EnvState",
    "Model",
    "batched",
    "make",
    "make_model",
    "names",
    "origin",
    "register",
]
