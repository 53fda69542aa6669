"""The pixel encoder's convolutions (issue #22): im2col products against XLA's convolution.

`networks.Conv` runs each 3×3 convolution as one matrix product over the image's patches (im2col),
because XLA on the CPU runs a convolution inside the training scan 5–10× slower than outside it.
On a GPU the patches are a 9× larger intermediate in memory, and XLA's convolution (cuDNN) may be
the faster one. This times the paper's encoder (`networks.Encoder`: 3 convolutions of 32 filters,
stride 2 on the first) forward and backward — the gradient of a sum of its features with respect
to its parameters, what an update pays per encoder pass — both ways, on the same parameters and
frames, inside a `lax.scan` of `--iterations` steps as in the training chunk:

- ``im2col``: `networks.Encoder` itself (`conv="patches"`, the default);
- ``lax_conv``: `networks.Encoder(conv="xla")`, the same parameters through `lax.conv_general_dilated`.

With ``--seeds S`` each pass is `jax.vmap` over S sets of parameters and S batches, as in a
sweep's or the recipe search's vmapped seeds, where XLA's convolution becomes one convolution with
batched kernels (grouped over the seeds).

Per row: ``ms_per_pass`` (the scan's median wall over `--repeats` timed calls, divided by its
iterations; all S seeds together), ``frames_per_s`` (S × batch / ms_per_pass), the compile seconds,
and ``max_abs_diff`` between the two features on the first batch (float32 rounding, not bitwise).
``--tiny`` runs CPU sizes.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments.bench.common import Rows
from experiments.bench.compile_time import configure_xla


def timed_scan(fn, params, frames, iterations: int, repeats: int) -> tuple[float, float]:
    """(compile seconds, median seconds per pass) of `iterations` gradients of sum(fn) in one scan."""

    def step(p, x):
        g = jax.grad(lambda q: jnp.sum(fn(q, x)))(p)
        return jax.tree.map(lambda a, b: a - 1e-6 * b, p, g), None

    run = jax.jit(lambda p, xs: jax.lax.scan(step, p, xs)[0])
    xs = jnp.broadcast_to(frames, (iterations, *frames.shape))
    t = time.perf_counter()
    compiled = run.lower(params, xs).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(params, xs))  # the first call
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(params, xs))
        walls.append(time.perf_counter() - t)
    return compile_s, statistics.median(walls) / iterations


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="64,256,1024")
    p.add_argument("--size", type=int, default=64, help="frame height and width")
    p.add_argument("--frames", type=int, default=3, help="stacked RGB frames (channels 3F)")
    p.add_argument("--iterations", type=int, default=20, help="gradients per timed scan")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seeds", type=int, default=1, help="parameter sets vmapped (a sweep's seeds)")
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.tiny:
        args.batch_sizes, args.size, args.iterations, args.repeats = "4", 16, 2, 1
    configure_xla()

    from ddpg_jax import networks

    shape = (args.size, args.size, 3 * args.frames)
    encoder, xla = networks.Encoder(shape), networks.Encoder(shape, conv="xla")
    meta = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "image_shape": shape}
    emit = Rows(args.json, meta).emit
    seeds = args.seeds
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        key = jax.random.key(batch)
        frames = jax.random.randint(key, (seeds, batch, math.prod(shape)), 0, 256).astype(jnp.uint8)
        params = jax.vmap(lambda k, x=frames[0]: encoder.init(k, x)["params"])(
            jax.random.split(jax.random.key(0), seeds)
        )
        impls = {
            "im2col": jax.vmap(lambda q, x: encoder.apply({"params": q}, x)),
            "lax_conv": jax.vmap(lambda q, x: xla.apply({"params": q}, x)),
        }
        diff = float(jnp.max(jnp.abs(impls["im2col"](params, frames) - impls["lax_conv"](params, frames))))
        for name, fn in impls.items():
            compile_s, per = timed_scan(fn, params, frames, args.iterations, args.repeats)
            emit(
                {
                    "figure": "conv",
                    "impl": name,
                    "seeds": seeds,
                    "batch": batch,
                    "ms_per_pass": per * 1e3,
                    "frames_per_s": seeds * batch / per,
                    "compile_s": compile_s,
                    "max_abs_diff": diff,
                }
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
