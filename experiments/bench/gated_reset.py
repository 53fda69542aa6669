"""`envs.core.gated_reset` under vmap with every `done` false: does the reset still run? (issue #19)

The reset here is ~0.1 s of matmuls that depend only on its key. Printed: milliseconds per call
of nothing, of the reset alone, and of the gated reset (unbatched, and vmapped over 8 keys).

    JAX_PLATFORMS=cpu python -m experiments.bench.gated_reset
"""

import time

import jax
import jax.numpy as jnp

from envs.core import gated_reset


def heavy(key):  # ~0.1 s of work that depends only on key
    x = jax.random.normal(key, (256, 256))
    return jax.lax.fori_loop(0, 200, lambda i, x: jnp.tanh(x @ x / 256.0), x)


def main() -> None:
    cur = jnp.zeros((256, 256))
    f_gated = jax.jit(lambda key, done: gated_reset(done, heavy, cur, key))
    f_none = jax.jit(lambda key, done: jnp.where(done, 1.0, 0.0) + cur)
    f_heavy = jax.jit(heavy)
    k = jax.random.key(0)
    done = jnp.zeros((), bool)
    for name, f, args in [
        ("nothing", f_none, (k, done)),
        ("heavy alone", f_heavy, (k,)),
        ("gated, done=False", f_gated, (k, done)),
    ]:
        jax.block_until_ready(f(*args))
        t = time.perf_counter()
        for _ in range(5):
            jax.block_until_ready(f(*args))
        print(f"{name:20s} {(time.perf_counter() - t) / 5 * 1e3:8.2f} ms")
    print("while in optimized HLO:", "while" in f_gated.lower(k, done).compile().as_text())
    keys = jax.random.split(k, 8)
    dones = jnp.zeros((8,), bool)
    fv = jax.jit(jax.vmap(lambda key, done: gated_reset(done, heavy, cur, key)))
    fh = jax.jit(jax.vmap(heavy))
    for name, f in [("vmap heavy", fh), ("vmap gated False", fv)]:
        args = (keys,) if f is fh else (keys, dones)
        jax.block_until_ready(f(*args))
        t = time.perf_counter()
        for _ in range(3):
            jax.block_until_ready(f(*args))
        print(f"{name:20s} {(time.perf_counter() - t) / 3 * 1e3:8.2f} ms")


if __name__ == "__main__":
    main()
