"""Benchmark driver (`make bench`): runs the chosen figures, each in its own process, JSON per figure.

Figures (issue #8 numbers in brackets where the issue gives one):

  physics    ddpg_fast: vmapped env.step in lax.scan, the physics ceiling
  chunk      ddpg_fast: the training chunk's env-steps/s and updates/s, and collection only
  score      ddpg_fast: our time-to-score on cartpole_swingup (sac_score runs it too, beside Brax)
  seeds      seed_scaling: 1…256 seeds vmapped into one program
  kernel     [3] kernel: DDPG/TD3/NAF updates/s vs a plain optax/flax update
  sac_score  [4] peers: Brax SAC (Playground's config) vs ours, wall seconds to a return threshold
  rejax_td3  [5] peers: rejax TD3 vs our TD3, env-steps/s on brax/halfcheetah
  compile    [7] compile_time: cold and warm start of `ddpg-jax train`
  memory     [8] memory: replay bytes per transition, seeds that fit on the card
  planner    planner (issue #6): iLQG MPC return and ms per control step on the four tasks

Each figure runs as `python -m experiments.bench.<module> ... --json OUT_DIR/<figure>.json` in a fresh
process (its own JAX, its own GPU memory, its own compilation-cache setting), its output copied to
the console and to OUT_DIR/<figure>.log; OUT_DIR/index.json records every figure's command, exit
code and wall seconds, rewritten after each. A figure that fails or exceeds ``--timeout`` does not
stop the others (its JSON keeps the rows it wrote). Exit code 1 if any figure failed.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

FIGURES = {
    "physics": ("experiments.bench.ddpg_fast", ["--figures", "physics"]),
    "chunk": ("experiments.bench.ddpg_fast", ["--figures", "chunk"]),
    "score": ("experiments.bench.ddpg_fast", ["--figures", "score"]),
    "seeds": ("experiments.bench.seed_scaling", []),
    "kernel": ("experiments.bench.kernel", []),
    "sac_score": ("experiments.bench.peers", ["--figures", "brax_sac,ours_score"]),
    "rejax_td3": ("experiments.bench.peers", ["--figures", "rejax_td3,ours_td3"]),
    "compile": ("experiments.bench.compile_time", []),
    "memory": ("experiments.bench.memory", []),
    "planner": ("experiments.bench.planner", []),
}
ISSUE_NUMBERS = {"3": "kernel", "4": "sac_score", "5": "rejax_td3", "7": "compile", "8": "memory"}
DEFAULT = "physics,chunk,seeds,kernel,sac_score,rejax_td3,compile,memory,planner"
TAKES_OUT = {"physics", "chunk", "score", "sac_score", "rejax_td3"}  # run directories for --out
TAKES_TINY = set(FIGURES)


def resolve(names: str) -> list[str]:
    """Figure names from a comma list of names or issue numbers; unknown ones raise SystemExit(2)."""
    out = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        name = ISSUE_NUMBERS.get(name, name)
        if name not in FIGURES:
            allowed = ", ".join([*FIGURES, *ISSUE_NUMBERS])
            print(f"run: error: unknown figure {name!r}; choose from {allowed}", file=sys.stderr)
            raise SystemExit(2)
        if name not in out:
            out.append(name)
    return out


def command(
    name: str, out_dir: Path, *, runs_dir: Path, tiny: bool, extra: list[str], python: str
) -> list[str]:
    module, base = FIGURES[name]
    cmd = [python, "-m", module, *base, "--json", str(out_dir / f"{name}.json")]
    if name in TAKES_OUT:
        cmd += ["--out", str(runs_dir / name)]
    if tiny and name in TAKES_TINY:
        cmd.append("--tiny")
    return cmd + extra


def run_one(cmd: list[str], log: Path, timeout: float | None) -> tuple[int | None, float, bool]:
    """Run `cmd` in its own process group, copying its output to the console and `log`.

    Returns (exit code, wall seconds, timed out). On timeout the group gets SIGTERM, then SIGKILL.
    """
    t = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
        )

        def copy():
            for line in proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()
                f.write(line)
                f.flush()

        reader = threading.Thread(target=copy, daemon=True)
        reader.start()
        timed_out = False
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        reader.join(timeout=5)
    return proc.returncode, time.perf_counter() - t, timed_out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--figures", default=DEFAULT, help="comma list of figure names or issue numbers")
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test sizes for every figure")
    p.add_argument("--out-dir", type=Path, default=Path("runs/bench"), help="JSON, logs, index.json")
    p.add_argument(
        "--runs-dir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ddpg-bench-runs",
        help="run directories of the training figures (their checkpoints hold the replay)",
    )
    p.add_argument("--max-seconds", type=float, default=None, help="sac_score: wall cap per Brax SAC run")
    p.add_argument(
        "--args",
        action="append",
        default=[],
        metavar="FIGURE=ARGS",
        help="extra arguments for one figure, e.g. --args 'kernel=--updates 4000' (repeatable)",
    )
    p.add_argument("--timeout", type=float, default=None, help="seconds per figure (default: none)")
    p.add_argument("--python", default=sys.executable)
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    args = p.parse_args(argv)
    names = resolve(args.figures)
    extra: dict[str, list[str]] = {n: [] for n in names}
    for item in args.args:
        fig, _, text = item.partition("=")
        fig = ISSUE_NUMBERS.get(fig.strip(), fig.strip())
        if fig not in FIGURES:
            print(f"run: error: --args {item!r}: unknown figure {fig!r}", file=sys.stderr)
            return 2
        extra.setdefault(fig, []).extend(shlex.split(text))
    if args.max_seconds is not None and "sac_score" in extra:
        extra["sac_score"] += ["--max-seconds", str(args.max_seconds)]

    plan = [
        (
            n,
            command(
                n, args.out_dir, runs_dir=args.runs_dir, tiny=args.tiny, extra=extra[n], python=args.python
            ),
        )
        for n in names
    ]
    if args.dry_run:
        for name, cmd in plan:
            print(f"{name}: {shlex.join(cmd)}")
        return 0
    args.out_dir.mkdir(parents=True, exist_ok=True)
    index = []
    for name, cmd in plan:
        print(f"== {name}: {shlex.join(cmd)}", flush=True)
        rc, wall, timed_out = run_one(cmd, args.out_dir / f"{name}.log", args.timeout)
        index.append(
            {
                "figure": name,
                "command": cmd,
                "returncode": rc,
                "timed_out": timed_out,
                "wall_s": wall,
                "json": str(args.out_dir / f"{name}.json"),
            }
        )
        (args.out_dir / "index.json").write_text(json.dumps(index, indent=1))
        print(f"== {name}: exit {rc}{' (timed out)' if timed_out else ''} after {wall:.1f} s", flush=True)
    failed = [e["figure"] for e in index if e["returncode"] != 0]
    print(json.dumps({"figures": names, "failed": failed, "out_dir": str(args.out_dir)}))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
