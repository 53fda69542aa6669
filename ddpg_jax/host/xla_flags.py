"""The XLA flags this trainer sets before JAX starts a backend (reproducibility by construction).

XLA reads `XLA_FLAGS` once, when the first backend initialises, so `configure` must run before the
first computation; importing `ddpg_jax` (or jax) computes nothing, so the order is: imports, then
`ddpg_jax.configure_xla()`, then code. The CLI and `tests/conftest.py` do so; a call after JAX has
started a backend raises instead of silently doing nothing.

* CPU, always: `--xla_cpu_use_fusion_emitters=false` and `--xla_cpu_experimental_ynn_fusion_type=`
  (empty). XLA's newer CPU fusion emitters and its YNNPACK library fusions tile a fused loop or a
  fused multiply-reduce (LayerNorm's backward pass, Adam inside a `lax.scan`) by the sizes of the
  outer (vmapped) axes, so seed k of a vmapped sweep differed from the solo run of seed k in the
  last bits (2e-10 in the actor's parameters after two updates, growing over a run). With both off,
  XLA's elemental emitter gives the same bits for any run-axis width of 2 or more
  (`tests/test_sweep.py`, `tests/test_ddpg.py`). A width of 1 is compiled differently still (XLA
  simplifies the size-1 axis away, and with layer norm — the `fast` preset — or TD3's twin critics
  the layouts and reduction orders then differ, ~1e-9 after one update); so on CPU `driver.drive`
  never compiles fewer than two runs per device (`driver.program_width`). A sweep sharded over several
  devices still differs from the unsharded one in the last bits (the partitioned program compiles
  differently; a known gap, tested to a tolerance). On a
  2-core CPU the `fast` training chunk ran no slower (730 vs 417 and 827 env-steps/s without and
  with them, three alternating measurements on a machine shared with other work).
* GPU, on request (`--deterministic`): `--xla_gpu_deterministic_ops=true`, deterministic reductions
  and scatters at a cost measured in `benchmarks/RESULTS.md`.

One option goes with the compile of each program `host.programs` and `host.planner` build instead
(`compile_lowered`; a compile's options, unlike XLA_FLAGS, fail in Python where an XLA does not
know them rather than abort the process):

* GPU, on request (`DDPG_JAX_AOT_THUNKS=1`; off by default, measured slower):
  `xla_gpu_experimental_aot_compiled_thunks`. A program's load from XLA's persistent cache costs
  ~5 ms a kernel on an H200 (`experiments/bench/program_kernels.py`, benchmarks/RESULTS.md,
  session 33). With the option, by XLA's own description, its cache entry holds the generated
  thunks as well, where by default it stops at the optimised HLO and the kernels' binary. Measured
  on an H200 with jax 0.11.2 (session 34), its entries load 1.2–1.5× slower than the default's:
  cartpole's `fast` chunk 3.11 s against 2.09 s. It stays as a switch for measuring later XLAs.
  Where this XLA does not know the option, the program compiles without it and one warning says so.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

AOT_THUNKS = "xla_gpu_experimental_aot_compiled_thunks"
CPU_BITWISE = ("--xla_cpu_use_fusion_emitters=false", "--xla_cpu_experimental_ynn_fusion_type=")
GPU_DETERMINISTIC = "--xla_gpu_deterministic_ops=true"


def _cpu_flags() -> tuple[str, ...]:
    """The CPU flags for this jaxlib. XLA aborts the process on a flag it does not know, so only
    versions checked by hand get any: jaxlib 0.10 (CI) both; 0.11 none (it dropped
    `xla_cpu_use_fusion_emitters`, checked on the GPU machine's 0.11.2)."""
    try:
        import jaxlib

        major, minor = (int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError):
        return ()
    return CPU_BITWISE if (major, minor) == (0, 10) else ()


def add(flag: str) -> None:
    """Append `flag` to XLA_FLAGS unless a setting of the same name is already there."""
    flags = os.environ.get("XLA_FLAGS", "")
    name = flag.split("=")[0]
    if not any(f.split("=")[0] == name for f in flags.split()):
        os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()


def configure(*, deterministic: bool = False) -> None:
    """Set the flags above; call before JAX's first computation (again later: a no-op when the flags
    are already set, a RuntimeError when a backend started without them)."""
    flags = [*_cpu_flags(), *([GPU_DETERMINISTIC] if deterministic else [])]
    missing = [f for f in flags if f.split("=")[0] not in os.environ.get("XLA_FLAGS", "")]
    if missing and _started():
        raise RuntimeError(
            f"JAX already started a backend without {missing}: call ddpg_jax.configure_xla() before "
            "the first JAX computation (imports first, then configure_xla(), then code)"
        )
    for flag in flags:
        add(flag)


def _started() -> bool:
    """Whether JAX has initialised a backend (XLA_FLAGS is read then, once)."""
    from jax._src import xla_bridge  # no public API says this; jax 0.10 and 0.11 both have it

    return bool(getattr(xla_bridge, "backends_are_initialized", lambda: bool(xla_bridge._backends))())


def compile_options() -> dict[str, bool]:
    """The options of each program's compile (see above): {} on the CPU, and on the GPU unless
    `DDPG_JAX_AOT_THUNKS=1`."""
    import jax

    if jax.default_backend() != "gpu" or os.environ.get("DDPG_JAX_AOT_THUNKS") != "1":
        return {}
    return {AOT_THUNKS: True}


def compile_lowered(lowered: Any) -> Any:
    """`lowered.compile()` (a `jax.stages.Lowered`, or anything whose `compile` takes its keywords)
    with `compile_options()`; without them, after one warning, where this XLA does not know them."""
    options = compile_options()
    if options:
        try:
            return lowered.compile(compiler_options=options)
        except Exception as error:  # noqa: BLE001 - XLA's error type for an unknown option varies
            if AOT_THUNKS not in str(error):
                raise
            warnings.warn(f"this XLA does not know {AOT_THUNKS}: compiled without it", stacklevel=2)
    return lowered.compile()
