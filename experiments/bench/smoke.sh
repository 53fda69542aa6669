#!/usr/bin/env bash
# GPU smoke test of the command-line paths on the device image (Python 3.12, jax 0.11): train, eval,
# export (and the exported artifact with jax alone), a model-based run, resume, and report. Prints a
# short log per step; run directories stay under /tmp, their summaries are copied to $OUT (if set).
set -uo pipefail
out=${OUT:-/tmp/smoke-out}; mkdir -p "$out"; runs=/tmp/smoke-runs; rm -rf "$runs"
cli() { python3 -m ddpg_jax.cli "$@"; }
step() { echo "== $*"; }
step "device"; python3 -c "import jax; print(jax.__version__, jax.devices())"
step "train cartpole_swingup 60K"; cli train --env cartpole_swingup --total-steps 60000 --out $runs/cp --no-progress 2>&1 | tail -6
step "eval"; cli eval $runs/cp --episodes 8 | tail -1
step "export"; cli export $runs/cp --out $runs/policy | tail -1
step "exported artifact, jax alone"
python3 - "$runs/policy/policy.jax" <<'PY'
import sys, jax, numpy as np
e = jax.export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
print("platforms", e.platforms, "actions", np.asarray(e.call(np.zeros((3, 5), np.float32))).round(3).tolist())
PY
step "resume to 80K"; cli resume $runs/cp --total-steps 80000 --no-progress 2>&1 | tail -2
step "model-based NAF reacher_easy"
cli train --env reacher_easy --algo naf --model-based --set imagination_steps=5 --set num_envs=16 \
  --set eval_every=16000 --total-steps 40000 --out $runs/mb --no-progress 2>&1 | tail -4
step "report"; cli report $runs/cp --no-plots 2>&1 | tail -3
cp $runs/cp/summary.json "$out/cp_summary.json"; cp $runs/mb/summary.json "$out/mb_summary.json" 2>/dev/null
cp $runs/policy/policy.json "$out/policy.json"
echo "== done"
