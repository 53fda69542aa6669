"""Test-session setup: the XLA flags the CLI sets (before JAX's first computation), so in-process
tests see the same programs as `ddpg-jax` does; and one cache directory of the session's own
($DDPG_JAX_CACHE, inherited by the tests' child processes), never the user's ~/.cache/ddpg-jax.
Tests of the caches themselves set their own."""

import atexit
import os
import shutil
import tempfile

from ddpg_jax.host import xla_flags

xla_flags.configure()
os.environ["DDPG_JAX_CACHE"] = tempfile.mkdtemp(prefix="ddpg-jax-tests-")
atexit.register(shutil.rmtree, os.environ["DDPG_JAX_CACHE"], ignore_errors=True)
