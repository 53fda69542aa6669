"""Benchmark rows in fresh processes (issue #20's protocol: cold caches, a process per seed and side).

A figure script that takes `--figures`, `--score-tasks`, `--keep-cache` and `--json` reruns itself
through `isolated` once per figure × task item, each pair over a cache directory of its own
(`DDPG_JAX_CACHE`): the first process cold, the next ones warm over what it left.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def isolated(
    module: str, argv: list[str], figures: list[str], tasks: list[str], modes: list[str], timeout: float
):
    """Each figure × task item in fresh processes (`python -m MODULE argv
    --figures F --score-tasks ITEM --keep-cache`), over a new cache directory per pair: the first
    process cold, then one more per further mode (warm). Yields each child's rows, tagged."""
    for item in tasks:
        for figure in figures:
            cache = tempfile.mkdtemp(prefix="ddpg-jax-isolated-")
            try:
                for mode in modes:
                    out = Path(cache) / f"rows-{mode}.json"
                    child = [sys.executable, "-m", module, *argv]
                    child += ["--figures", figure, "--score-tasks", item, "--keep-cache", "--json", str(out)]
                    env = {**os.environ, "DDPG_JAX_CACHE": str(Path(cache) / "cache")}
                    t = time.perf_counter()
                    proc = subprocess.run(child, env=env, capture_output=True, text=True, timeout=timeout)
                    wall = time.perf_counter() - t
                    if proc.returncode != 0 or not out.exists():
                        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
                        yield {"figure": f"{figure}_failed", "item": item, "process": mode, "why": tail[0]}
                        break
                    for row in json.loads(out.read_text())["rows"]:
                        yield {**row, "process": mode, "process_wall_s": wall}
            finally:
                shutil.rmtree(cache, ignore_errors=True)


def without(argv: list[str], flags: tuple[str, ...]) -> list[str]:
    """`argv` less `flags` and their values (`--flag value` or `--flag=value`)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in flags:
            skip = True
        elif not arg.startswith(tuple(f + "=" for f in flags)):
            out.append(arg)
    return out
