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

# The files whose tests are few and long run first (seconds in a two-worker suite, session 27:
# pixels 347, envs 248, distributed 241, bench 222, imagination 218, sweep 208, recipe 180). xdist
# would otherwise hand out files by their number of tests, most first, and these few-but-long ones
# came last, leaving one worker alone for minutes at the end. With `--no-loadscope-reorder` (the
# Makefile's) files go out in collection order, which this puts in that order, the rest after.
LONG_FIRST = (
    "test_pixels.py",
    "test_envs.py",
    "test_distributed.py",
    "test_bench.py",
    "test_imagination.py",
    "test_sweep.py",
    "test_recipe.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    # a stable sort: each file keeps its own order
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FIRST)))
