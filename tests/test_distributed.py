"""Sweeps over several processes on 127.0.0.1 (issue #21): two processes of two forced CPU devices
each against one process of four, resume, and the faults — a process that dies, one that never
joins, processes started with different arguments."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import test_sweep as sweep_tests

from ddpg_jax import cli
from ddpg_jax.host.checkpoint import latest_env_steps

CHILD = Path(__file__).with_name("child.py")
SMALL = [x for x in sweep_tests.SMALL if not x.startswith("total_steps=")]  # each test sets its own
SETS = [x for item in SMALL for x in ("--set", item)]
CLOCKS = ("charts/SPS", "charts/wall_seconds")
SEEDS = 6  # 8 runs wide over 4 devices: process 0 holds seeds 0-3, process 1 seeds 4-5 and the padding
STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def no_leftover_processes():
    """A failed test leaves no process of its sweeps running (they would wait for their peers)."""
    yield
    while STARTED:
        p = STARTED.pop()
        if p.poll() is None:
            p.kill()
            p.wait()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(argv, devices=2, probe="obs"):
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
    }
    spec = json.dumps({"probe": probe, "argv": argv})
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), spec], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    STARTED.append(proc)
    return proc


def cluster(argv, n=2, port=None, **kw):
    """`argv` in n processes joined at 127.0.0.1:port."""
    port = port or free_port()
    flags = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n)]
    return [start([*argv, *flags, "--process-id", str(i)], **kw) for i in range(n)]


def finish(procs, timeout=300):
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=timeout)
        outs.append((p.returncode, out.decode(), err.decode()))
    return outs


def ok(outs):
    for code, _, err in outs:
        assert code == 0, err[-3000:]


def lines(run_dir):
    text = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k not in CLOCKS} for x in text]


def sweep_argv(out, total):
    return ["sweep", "--env", "probe", "--seeds", str(SEEDS), "--no-progress", "--out", str(out), *SETS] + [
        "--set",
        f"total_steps={total}",
    ]


def test_a_model_based_sweep_over_two_processes_equals_one(tmp_path):
    """Model-based NAF's plug-in decides some branches once for all runs (a collective over the run
    axis): over two processes its sweep still equals the one-process sweep on four devices, bitwise."""
    from test_imagination import SWEEP_SETS, T_SWEEP

    sets = [x for item in SWEEP_SETS for x in ("--set", item)]
    argv = ["sweep", "--env", "linear", "--algo", "naf", "--model-based", "--seeds", "3", "--no-progress"]
    probe = f"linear:{T_SWEEP}"
    one = start([*argv, "--out", str(tmp_path / "one"), *sets], devices=4, probe=probe)
    ok(finish([one, *cluster([*argv, "--out", str(tmp_path / "two"), *sets], probe=probe)]))  # at once
    for seed in range(3):
        run = f"runs/base/seed_{seed}"
        two = lines(tmp_path / "two" / run)
        assert len(two) == 2 and two == lines(tmp_path / "one" / run), seed
        assert two[-1]["mb/imagined_updates"] > 0  # the plug-in ran: imagination rollouts were used


def test_a_process_that_dies_stops_the_other_and_the_resumed_sweep_equals_one_process(tmp_path):
    """One launch of two processes for three checks: process 1 killed after the first chunk stops
    process 0 with one line; relaunched, both resume from the last checkpoint; and every run then
    equals the one-process sweep of four devices, bitwise and each chunk once — the chunks the two
    processes ran before the kill (uninterrupted) and those after the resume alike."""
    out = tmp_path / "two"
    procs = cluster(sweep_argv(out, 20_000))  # 78 chunks of 256 env steps, a checkpoint after each
    deadline = time.time() + 240
    first = out / "runs" / "base" / "seed_0" / "metrics.jsonl"  # written by process 0 after a chunk
    while not (first.exists() and first.read_text()):
        assert procs[0].poll() is None and time.time() < deadline, procs[0].communicate()[1].decode()[-2000:]
        time.sleep(0.2)
    procs[1].kill()
    code, _, err = finish(procs[:1], timeout=120)[0]  # bounded: no hang until the runtime's timeouts
    assert "ddpg-jax: stopped: a process of the sweep went away" in err, err[-3000:]
    procs[1].wait()
    # a relaunch of both resumes from the last checkpoint (to two chunks past it: resuming all 78
    # would time orbax's multi-process saves, not the resume); beside it, the one-process sweep of
    # that length (the same program over the same four devices)
    done = latest_env_steps(out / "groups" / "g0")
    assert done is not None and done < 20_000
    total = done + 2 * 256
    one = start(sweep_argv(tmp_path / "one", total), devices=4)
    ok(finish([*cluster(["resume", str(out), "--total-steps", str(total), "--no-progress"]), one]))
    index = json.loads((out / "index.json").read_text())
    assert sorted(e["seed"] for e in index) == list(range(SEEDS))  # every seed once, by process 0
    for seed in range(SEEDS):  # seeds 0-3 on process 0, 4-5 on process 1
        run = out / "runs" / "base" / f"seed_{seed}"
        history = lines(run)
        assert [x["step"] for x in history] == list(range(512, total + 1, 256)), seed  # every chunk once
        assert history == lines(tmp_path / "one" / "runs" / "base" / f"seed_{seed}"), seed  # bitwise
        assert json.loads((run / "summary.json").read_text())["env_steps"] == total


def test_a_process_that_never_joins_and_mismatched_arguments(tmp_path):
    port = free_port()
    alone = start([*sweep_argv(tmp_path / "a", 512), "--coordinator", f"127.0.0.1:{port}"] + [
        "--num-processes", "2", "--process-id", "0", "--join-timeout", "5",
    ])  # fmt: skip
    code, _, err = finish([alone], timeout=120)[0]
    assert code == 1 and "ddpg-jax: stopped: the sweep's processes did not all join" in err
    port = free_port()
    a = start([*sweep_argv(tmp_path / "b", 512), "--coordinator", f"127.0.0.1:{port}"] + [
        "--num-processes", "2", "--process-id", "0",
    ])  # fmt: skip
    b = start([*sweep_argv(tmp_path / "b", 768), "--coordinator", f"127.0.0.1:{port}"] + [
        "--num-processes", "2", "--process-id", "1",
    ])  # fmt: skip
    for code, _, err in finish([a, b]):
        assert code == 2 and "was started with other arguments than process(es)" in err, err[-2000:]


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--coordinator", "127.0.0.1:1"], "go together"),
        (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "--process-id=2"),
        (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    ],
)
def test_bad_cluster_flags_exit_2(flags, needle, capsys, tmp_path):
    assert cli.main([*sweep_argv(tmp_path / "s", 512), *flags]) == 2
    assert needle in capsys.readouterr().err
