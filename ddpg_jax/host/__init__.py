"""The host: everything that happens outside the compiled programs.

- `rundir` — the run and sweep directory schema, the one reader and writer of its files;
- `presets`, `overrides` — the recipes, and the one `--set` / `--grid` parser;
- `driver` — program width, sharding, compiling and calling a run's programs, `train_run`;
- `logger` — metrics.jsonl, TensorBoard, progress, the non-finite guard;
- `checkpoint` — orbax checkpoints of the whole carry; `memory` — how many runs fit;
- `sweep` — seeds × grids and resume; `evaluate` — a checkpoint's greedy policy;
- `planner`, `score` — iLQG anchors and normalised scores; `statistics`, `report`, `plots`;
- `xla_flags` — the XLA flags the CLI sets before JAX starts.

Only `ddpg_jax.cli` (and the package's own facade) import these: the compiled core never does.
"""
