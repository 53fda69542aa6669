"""Where a task's load goes (issue #19): `envs.make(name)` profiled in a fresh process.

Prints the backend's start, the load's wall time, JAX's compiles during it (count and seconds: each
eager op on a GPU compiles a kernel) and cProfile's top functions by cumulative and by own time.

    python -m experiments.bench.envload --env cheetah_run [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cheetah_run")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    import jax

    jax.devices()
    t1 = time.perf_counter()
    compiles = {"count": 0, "seconds": 0.0}

    def listen(event: str, seconds: float, **_) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            compiles["count"] += 1
            compiles["seconds"] += seconds

    jax.monitoring.register_event_duration_secs_listener(listen)
    profile = cProfile.Profile()
    profile.enable()
    import envs

    try:
        env = envs.make(args.env)
        jax.block_until_ready(jax.tree.leaves(getattr(env, "__dict__", {})))
    finally:
        profile.disable()
        jax.monitoring.unregister_event_duration_listener(listen)
    t2 = time.perf_counter()
    print(
        f"{args.env}: backend {t1 - t0:.2f} s, load {t2 - t1:.2f} s, "
        f"{compiles['count']} compiles ({compiles['seconds']:.2f} s)"
    )
    for key in ("cumulative", "tottime"):
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats(key).print_stats(args.top)
        lines = text.getvalue().splitlines()
        header = next(i for i, line in enumerate(lines) if "ncalls" in line)
        print(f"by {key}:")
        print("\n".join(line[:160] for line in lines[header:] if line.strip()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
