"""Sweeps, reproducibility across processes, resume and kill -9 during saves (probe tasks, CPU)."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from probes import Probe

from ddpg_jax import cli
from ddpg_jax.config import ConfigError, HParams
from ddpg_jax.host import memory, sweep, xla_flags
from ddpg_jax.host.checkpoint import Checkpointer
from ddpg_jax.host.driver import RunSpec, drive, program_width
from ddpg_jax.host.overrides import apply_overrides
from ddpg_jax.host.presets import make_preset
from ddpg_jax.train import make_train

CHILD = Path(__file__).with_name("child.py")
SMALL = [
    "total_steps=1536",
    "num_envs=8",
    "batch_size=64",
    "replay_capacity=4096",
    "warmup_steps=256",
    "updates_per_step=2",
    "actor_hidden=32,32",
    "critic_hidden=32,32",
    "norm=none",
    "noise=gaussian",
    "eval_every=256",
    "eval_episodes=4",
    "checkpoint_every=1",
    "episode_length=1",
]
SETS = [x for item in SMALL for x in ("--set", item)]
# Keys that measure the machine, not the run.
CLOCKS = ("charts/SPS", "charts/wall_seconds")


def child(argv, probe="obs", **kw):
    spec = json.dumps({"probe": probe, "argv": argv})
    return subprocess.Popen(
        [sys.executable, str(CHILD), spec],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "JAX_PLATFORMS": "cpu", **kw.pop("env", {})},
        **kw,
    )


def finish(proc, timeout=600):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err.decode()[-2000:]
    return out.decode()


def lines(run_dir):
    out = []
    for text in (Path(run_dir) / "metrics.jsonl").read_text().splitlines():
        d = json.loads(text)
        out.append({k: v for k, v in d.items() if k not in CLOCKS})
    return out


def small_cfg(**extra):
    cfg, hp = make_preset("fast", "probe", "ddpg")
    return apply_overrides(cfg, hp, SMALL + [f"{k}={v}" for k, v in extra.items()])


def test_two_processes_same_seed_are_bitwise_equal_and_resume_equals_uninterrupted(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    a = child(["train", "--env", "probe", "--seed", "3", "--out", str(full), "--no-progress", *SETS])
    b = child(
        [
            "train",
            "--env",
            "probe",
            "--seed",
            "3",
            "--out",
            str(part),
            "--no-progress",
            *SETS,
            "--total-steps",
            "896",
        ]
    )
    finish(a), finish(b)
    la, lb = lines(full), lines(part)
    assert len(la) == 5 and len(lb) == 3
    assert la[:3] == lb  # same seed, two processes: every metric bitwise equal (JSON floats round-trip)
    # resume the short run in a fresh process to the full length: equal to the uninterrupted run
    finish(child(["resume", str(part), "--total-steps", "1536", "--no-progress"]))
    assert lines(part) == la
    # the resumed run's final carry equals the uninterrupted one's, leaf for leaf
    cfg, hp = small_cfg()
    trainer = make_train(cfg, Probe("obs"))
    w = program_width(1)  # the run and its copy on CPU
    keys = jnp.stack([jax.random.key(3)] * w)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, jax.tree.map(lambda x: jnp.asarray([x] * w), hp))
    sa, _ = Checkpointer(full).restore(abstract)
    sb, _ = Checkpointer(part).restore(abstract)
    leaves = lambda s: [
        np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
        for x in jax.tree.leaves(s)
    ]
    for x, y in zip(leaves(sa), leaves(sb), strict=True):
        np.testing.assert_array_equal(x, y)


def test_different_seeds_differ_and_vmapped_seed_matches_solo(tmp_path):
    cfg, hp = small_cfg(total_steps=1024)
    hp = HParams(**{k: float(v) for k, v in hp._asdict().items()})

    def go(name, seeds):
        runs = [RunSpec(s, hp, tmp_path / name / str(s)) for s in seeds]
        for r in runs:
            r.out.mkdir(parents=True)
        drive(cfg, Probe("obs"), runs, tmp_path / name, progress=False, plots=False)
        return {s: lines(tmp_path / name / str(s)) for s in seeds}

    solo, vm = go("solo", [1]), go("vmapped", [0, 1, 2])
    assert vm[0][-1]["losses/critic_loss"] != vm[1][-1]["losses/critic_loss"]
    assert all(os.environ["XLA_FLAGS"].count(f) == 1 for f in xla_flags.CPU_BITWISE)  # conftest, as the CLI
    assert solo[1] == vm[1]  # seed 1 alone and inside a width-3 vmap: every metric bitwise equal


def test_resume_of_a_carry_stored_at_another_run_width(tmp_path, monkeypatch):
    """A checkpoint written by a program of one run (a GPU run, or one from before CPU programs held
    two runs per device) resumes on the CPU's two-run program: the restored run is padded with a copy
    of itself. The two widths are different programs (XLA drops an axis of size 1), equal only to
    float32 rounding in what they reduce: on an AMD EPYC one metric of one chunk (the actor loss, a
    batch mean) differs by one ulp, where the machine of earlier sessions gave the same bits; the
    carry's own values stay exact (every other metric agrees bit for bit)."""
    import ddpg_jax.host.driver

    cfg_full, hp = small_cfg()
    cfg_part, _ = small_cfg(total_steps=896)
    hp = HParams(**{k: float(v) for k, v in hp._asdict().items()})

    def go(name, cfg, **kw):
        spec = RunSpec(3, hp, tmp_path / name / "run")
        spec.out.mkdir(parents=True, exist_ok=True)
        drive(cfg, Probe("obs"), [spec], tmp_path / name, progress=False, plots=False, **kw)
        return lines(spec.out)

    monkeypatch.setattr(ddpg_jax.host.driver, "min_runs_per_device", lambda: 1)
    full = go("full", cfg_full)
    go("part", cfg_part)
    monkeypatch.undo()
    assert program_width(1) == 2
    resumed = go("part", cfg_full, resume=True)
    assert [sorted(x) for x in resumed] == [sorted(x) for x in full] and len(full) == 5
    for got, want in zip(resumed, full, strict=True):
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=2e-7, atol=0, err_msg=f"{k} at {want['step']}")


def test_kill_during_saves_leaves_a_loadable_checkpoint(tmp_path):
    out = tmp_path / "killed"
    argv = ["train", "--env", "probe", "--out", str(out), "--no-progress", *SETS, "--total-steps", "60000"]
    cfg, hp = small_cfg()
    trainer = make_train(cfg, Probe("obs"))
    w = program_width(1)
    abstract = jax.eval_shape(
        jax.vmap(trainer.init),
        jnp.stack([jax.random.key(0)] * w),
        jax.tree.map(lambda x: jnp.asarray([x] * w), hp),
    )
    rng = random.Random(0)
    for attempt in range(3):
        proc = child(argv if attempt == 0 else ["resume", str(out), "--no-progress"])
        deadline = time.time() + 300
        while not (out / "checkpoints").exists() or not any(
            p.name.isdigit() for p in (out / "checkpoints").iterdir()
        ):
            assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
            assert time.time() < deadline
            time.sleep(0.2)
        time.sleep(rng.uniform(0.5, 3.0))  # saves happen every chunk: land somewhere among them
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state, meta = Checkpointer(out).restore(abstract)
        assert int(meta["chunks_done"]) >= 0
        assert np.all(np.isfinite(np.asarray(state.agent.critic["params"]["out"]["kernel"])))


def test_sweep_groups_grid_and_memory_split_give_the_same_numbers(tmp_path, monkeypatch):
    import ddpg_jax.host.driver

    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: Probe("obs"))
    base = dict(
        env="probe",
        algo="ddpg",
        preset="fast",
        seeds=2,
        sets=SMALL + ["total_steps=768"],
        grid=["critic_lr=1e-3,3e-3"],
        progress=False,
    )
    one = sweep.run_sweep(**base, out=tmp_path / "one")
    cfg, _ = small_cfg(total_steps=768)  # a memory limit that fits 2 of the 4 runs
    per_run = memory.bytes_per_run(cfg, 1, 1, 1)
    split = sweep.run_sweep(**base, out=tmp_path / "split", memory_limit_gb=2.5 * per_run / 2**30)
    assert one["groups"] == 1 and split["groups"] == 2
    record = json.loads((tmp_path / "split" / "sweep.json").read_text())
    assert [len(g["runs"]) for g in record["groups"]] == [2, 2]
    for a, b in zip(one["index"], split["index"], strict=True):
        assert a["dir"] == b["dir"]
        for x, y in zip(
            lines(tmp_path / "one" / a["dir"]), lines(tmp_path / "split" / b["dir"]), strict=True
        ):
            assert x == y  # same group width, same program: bitwise
    labels = sorted({e["label"] for e in one["index"]})
    assert labels == ["critic_lr=0.001", "critic_lr=0.003"]
    # each run directory is a complete run record
    run = tmp_path / "one" / one["index"][0]["dir"]
    assert {"config.json", "metrics.jsonl", "summary.json"} <= {p.name for p in run.iterdir()}


def test_a_sweep_stopped_between_groups_resumes_every_group(tmp_path, monkeypatch):
    """sweep.json holds the whole plan before the first group runs: a sweep of two static grid
    points (two programs, one group each) stopped after the first resumes the second from its
    beginning, and every run then equals the uninterrupted sweep's bitwise."""
    import ddpg_jax.host.driver

    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: Probe("obs"))
    base = dict(
        env="probe",
        algo="ddpg",
        preset="fast",
        seeds=2,
        sets=SMALL,
        grid=["batch_size=32,64"],
        progress=False,
    )
    full = sweep.run_sweep(**base, out=tmp_path / "full")
    assert full["groups"] == 2
    drive, calls = ddpg_jax.host.driver.drive, []

    def stop_at_the_second(*args, **kw):
        calls.append(args[3])
        if len(calls) == 2:
            raise KeyboardInterrupt  # the user's ^C (or a job's time limit) between the groups
        return drive(*args, **kw)

    monkeypatch.setattr(ddpg_jax.host.driver, "drive", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(**base, out=tmp_path / "part")
    record = json.loads((tmp_path / "part" / "sweep.json").read_text())
    assert [g["id"] for g in record["groups"]] == ["g0", "g1"]  # the plan, though g1 never began
    assert [g["static"] for g in record["groups"]] == [{"batch_size": 32}, {"batch_size": 64}]
    assert len(json.loads((tmp_path / "part" / "index.json").read_text())) == 2
    shutil.copytree(tmp_path / "part", tmp_path / "none")
    shutil.rmtree(tmp_path / "none" / "groups")  # as if stopped before the first group's warm-up
    monkeypatch.setattr(ddpg_jax.host.driver, "drive", drive)
    resumed = sweep.resume(tmp_path / "part", progress=False)
    assert len(resumed["summaries"]) == 4
    index = json.loads((tmp_path / "part" / "index.json").read_text())
    assert sorted(e["dir"] for e in index) == sorted(e["dir"] for e in full["index"])
    for entry in full["index"]:
        a, b = lines(tmp_path / "full" / entry["dir"]), lines(tmp_path / "part" / entry["dir"])
        assert len(a) == 5 and a == b  # 5 chunks of 256 env steps after the warm-up, bitwise
    # a sweep none of whose groups began has nothing to resume: one line, exit 2
    assert cli.main(["resume", str(tmp_path / "none")]) == 2


def test_sharded_sweep_equals_unsharded(tmp_path):
    argv = ["sweep", "--env", "probe", "--seeds", "3", "--no-progress", *SETS, "--set", "total_steps=768"]
    plain = child([*argv, "--out", str(tmp_path / "plain")])
    forced = child(
        [*argv, "--out", str(tmp_path / "sharded")],
        env={"XLA_FLAGS": "--xla_force_host_platform_device_count=4"},
    )
    finish(plain), finish(forced)
    for seed in range(3):
        a = lines(tmp_path / "plain" / "runs" / "base" / f"seed_{seed}")
        b = lines(tmp_path / "sharded" / "runs" / "base" / f"seed_{seed}")
        for x, y in zip(a, b, strict=True):
            for k in x:  # 3 runs padded to 8 over 4 devices (two per device) vs width 3 in one program:
                # float32 rounding, not bitwise (the SPMD-partitioned program is compiled differently;
                # measured: at most 2.4e-7 relative, in the Q values and losses; returns bitwise)
                np.testing.assert_allclose(
                    np.asarray(x[k], float), np.asarray(y[k], float), rtol=1e-5, atol=1e-8
                )
    summary = json.loads((tmp_path / "sharded" / "runs" / "base" / "seed_0" / "summary.json").read_text())
    assert summary["runs_in_program"] == 3


def test_host_memory_counts_the_page_cache_it_can_drop(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal: 24000000 kB\nMemFree: 1000000 kB\nMemAvailable: 18000000 kB\n")
    assert memory.host_available_bytes(str(meminfo)) == 18_000_000 * 1024  # not MemFree's 1 GB
    free = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")  # no such file: the free pages
    assert 0.5 * free <= memory.host_available_bytes(str(tmp_path / "none")) <= 2 * free


def test_a_train_run_that_cannot_fit_exits_2_before_anything_is_written(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda limit_gb: 2**30)  # 1 GiB free
    out = tmp_path / "px"  # from pixels: 36 864 B a transition of 64×64 frames, ×10⁶ ≈ 34 GiB a run
    argv = ["train", "--env", "cartpole_swingup", "--out", str(out), "--set", "pixels=true"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1.00 GiB is free; lower replay_capacity" in err[0], err
    # two runs (a CPU program's least) of 10⁶ × (36 864 + 36 + 36 864 / 334) B of replay: 68.94 GiB, and
    # their networks and working memory
    need = float(err[0].split("needs ~")[1].split(" GiB")[0])
    assert 2 * 1e6 * (36_864 + 36 + 36_864 / 334) / 2**30 < need < 75, err
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["sweep", "--env", "probe", "--seeds", "0"], "--seeds=0"),
        (["sweep", "--env", "probe", "--grid", "bogus=1,2"], "--grid bogus=1,2: unknown key 'bogus'"),
        (["sweep", "--env", "probe", "--grid", "num_envs=a,b"], "expected a value of type int"),
        (["resume", "/nonexistent/run"], "neither a run nor a sweep"),
        (["sweep", "--env", "pendulum_swingup", "--memory-limit-gb", "1e-6"], "run(s) per device need ~"),
    ],
)
def test_bad_sweep_input_exits_2(argv, needle, capsys, tmp_path):
    try:
        code = cli.main([*argv, *(["--out", str(tmp_path / "s")] if argv[0] == "sweep" else [])])
    except SystemExit as exit:
        code = exit.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and needle in err, err


def test_resume_without_checkpoint_exits_2(capsys, tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert cli.main(["resume", str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_eval_restores_the_checkpoint_and_reports_returns(tmp_path, capsys, monkeypatch):
    import ddpg_jax.host.driver

    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: Probe("obs"))
    out = tmp_path / "run"
    argv = ["train", "--env", "probe", "--out", str(out), "--no-progress", *SETS, "--set", "total_steps=700"]
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    # what compiles is said before it does, and how long it took, with the persistent cache's part
    assert "probe: program cache off for this run: its task is not from the registry" in err
    assert "probe: tracing init, warmup, chunk, evaluate for 2 run(s) × 8 env(s)" in err
    assert "probe: compiled init, warmup, chunk, evaluate in " in err and "XLA's persistent cache" in err
    # 700 env steps run as whole chunks after the warm-up: 256 + 2 × 256 = 768, and it is said
    assert "note: total_steps=700 runs as 768 env steps: 256 of warm-up, then 2 whole chunks of 256" in err
    # the start's phases, in the order they ran (compile_time reads them from the process start)
    timeline = json.loads((out / "summary.json").read_text())["timeline"]
    phases = [
        "drive",
        "set_up",
        "init_compiled",  # the other programs compile on while init and the warm-up run
        "initialized",
        "warmed_up",
        "checkpointed",
        "compiled",
        "first_chunk",
        "first_evaluation",
    ]
    assert sorted(timeline, key=timeline.get) == phases
    assert cli.main(["eval", str(out), "--episodes", "8"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # Probe "obs": reward = obs = ±1 on the only step, whatever the action: returns are ±1.
    assert result["episodes"] == 8 and result["checkpoint_step"] == 768
    assert abs(result["mean"]) <= 1.0 and result["std"] > 0.5
    # resume may continue a run, never shorten it: a one-line refusal, and the record unchanged
    record = (out / "config.json").read_text(), (out / "summary.json").read_text()
    assert cli.main(["resume", str(out), "--total-steps", "500"]) == 2
    assert "fewer than the 768 env steps the checkpoint" in capsys.readouterr().err
    assert ((out / "config.json").read_text(), (out / "summary.json").read_text()) == record


def test_a_sweep_run_evaluates_and_resume_updates_the_index(tmp_path, capsys, monkeypatch):
    import ddpg_jax.host.driver

    monkeypatch.setattr(ddpg_jax.host.driver, "make_env", lambda cfg: Probe("obs"))
    root = tmp_path / "s"
    argv = ["sweep", "--env", "probe", "--seeds", "2", "--no-progress", *SETS, "--set", "total_steps=512"]
    assert cli.main([*argv, "--grid", "tau=0.01,0.1", "--out", str(root)]) == 0
    run = root / "runs" / "tau=0.1" / "seed_1"  # its carry is in the group's, third on the run axis
    assert cli.main(["eval", str(run), "--episodes", "4"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["checkpoint_step"] == 512 and result["episodes"] == 4 and abs(result["mean"]) <= 1.0
    assert cli.main(["resume", str(root), "--total-steps", "1024", "--no-progress"]) == 0
    index = json.loads((root / "index.json").read_text())
    assert len(index) == 4 and {e["summary"]["env_steps"] for e in index} == {1024}
    assert {e["dir"] for e in index} == {f"runs/tau={t}/seed_{s}" for t in ("0.01", "0.1") for s in (0, 1)}


def test_restore_runs_reads_the_stored_width_first(tmp_path):
    """`Checkpointer.stored_width` is the leading axis the carry was saved with, and `restore_runs`
    restores at it without first trying (and failing at) the other widths it is given."""
    tree = {"w": jnp.arange(6.0).reshape(3, 2), "n": jnp.arange(3, dtype=jnp.int32)}
    ckpt = Checkpointer(tmp_path, keep=1)
    assert ckpt.stored_width() is None
    ckpt.save(5, tree, {"chunks_done": 1})
    ckpt.wait()
    assert ckpt.stored_width() == 3 and ckpt.stored_width(5) == 3
    asked = []

    def abstract_of(w):
        asked.append(w)
        return {"w": jax.ShapeDtypeStruct((w, 2), jnp.float32), "n": jax.ShapeDtypeStruct((w,), jnp.int32)}

    state, meta, stored = ckpt.restore_runs(abstract_of, [2, 1, 3])
    assert (stored, asked, meta["chunks_done"]) == (3, [3], 1)
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(6.0).reshape(3, 2))
    # a carry that fits no width asked (another config's: here 4 columns) is one line, exit 2's error
    wide = lambda w: {**abstract_of(w), "w": jax.ShapeDtypeStruct((w, 4), jnp.float32)}  # noqa: E731
    with pytest.raises(ConfigError, match=r"the stored carry does not fit this run's program") as err:
        ckpt.restore_runs(wide, [2, 3])
    assert "\n" not in str(err.value) and asked[-2:] == [3, 2]  # the stored width first, then the rest
    ckpt.close()
