"""Entry point for tests that need a fresh process: `python tests/child.py JSON`.

The JSON names a probe task and `ddpg-jax` CLI arguments; the probe replaces the task registry so
that the child compiles in seconds. "linear:T" is `test_imagination.linear_env(T)`, the linear task
of the model-based tests.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from probes import Probe  # noqa: E402

import ddpg_jax.host.driver  # noqa: E402
from ddpg_jax import cli  # noqa: E402

if __name__ == "__main__":
    spec = json.loads(sys.argv[1])
    if spec["probe"].startswith("linear:"):
        from functools import cache

        @cache
        def made():  # imported and built after the CLI set the XLA flags (the module computes)
            from test_imagination import linear_env

            return linear_env(int(spec["probe"].split(":")[1]))

        ddpg_jax.host.driver.make_env = lambda cfg: made()
    else:
        ddpg_jax.host.driver.make_env = lambda cfg: Probe(spec["probe"])
    sys.exit(cli.main(spec["argv"]))
