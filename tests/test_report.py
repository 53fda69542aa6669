"""`ddpg-jax report`: IQM, stratified bootstrap, grouping of run directories, table and plots."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddpg_jax import cli
from ddpg_jax.host import report as rp
from ddpg_jax.host import rundir, score, statistics, thresholds

# IQM ---------------------------------------------------------------------------------------------


def test_iqm_multiple_of_four():
    # n=4: each value holds 1/4 of the mass; [0.25, 0.75] covers exactly the 2nd and 3rd -> (2+3)/2.
    assert statistics.iqm([1, 2, 3, 4]) == pytest.approx(2.5)
    assert statistics.iqm([4, 1, 3, 2]) == pytest.approx(2.5)  # order does not matter
    # n=8: the middle four sorted values 3, 4, 5, 100 -> 28; the outliers 0, 1 and 1e6, 1e9 drop out.
    assert statistics.iqm([1e9, 0, 3, 100, 1, 4, 1e6, 5]) == pytest.approx((3 + 4 + 5 + 100) / 4)
    # Divisible by 4 it is the 25% trimmed mean.
    x = np.random.default_rng(0).normal(size=12)
    assert statistics.iqm(x) == pytest.approx(np.sort(x)[3:9].mean())


def test_iqm_fractional_weights():
    # n=5: value i holds [(i-1)/5, i/5]. Overlaps with [.25, .75]: x1 [0,.2] -> 0; x2 [.2,.4] -> .15;
    # x3 [.4,.6] -> .2; x4 [.6,.8] -> .15; x5 -> 0. Divided by .5: weights (0, .3, .4, .3, 0).
    np.testing.assert_allclose(statistics.iqm_weights(5), [0, 0.3, 0.4, 0.3, 0], atol=1e-12)
    assert statistics.iqm([10, 20, 30, 40, 1000]) == pytest.approx(0.3 * 20 + 0.4 * 30 + 0.3 * 40)
    # n=6: x2 [1/6,2/6] overlaps 2/6-1/4 = 1/12, x3 and x4 fully (1/6 each), x5 1/12.
    # Divided by .5: (0, 1/6, 1/3, 1/3, 1/6, 0).
    np.testing.assert_allclose(statistics.iqm_weights(6), [0, 1 / 6, 1 / 3, 1 / 3, 1 / 6, 0], atol=1e-12)
    # Sorted: -100, 0, 6, 12, 18, 24 -> 0/6 + 6/3 + 12/3 + 18/6 = 9.
    assert statistics.iqm([0, 6, 12, 18, 24, -100]) == pytest.approx(9.0)
    # n=3: x1 [0,1/3] overlaps 1/12, x2 all 1/3, x3 1/12 -> (1/6, 2/3, 1/6).
    np.testing.assert_allclose(statistics.iqm_weights(3), [1 / 6, 2 / 3, 1 / 6], atol=1e-12)
    assert statistics.iqm([0, 3, 6]) == pytest.approx(3.0)
    assert statistics.iqm([0, 0, 6]) == pytest.approx(1.0)
    # n=1, n=2: the value itself, the plain mean.
    assert statistics.iqm([7.0]) == 7.0
    assert statistics.iqm([1.0, 4.0]) == pytest.approx(2.5)
    for n in range(1, 20):
        assert statistics.iqm_weights(n).sum() == pytest.approx(1.0)


def test_iqm_axis():
    x = np.array([[1, 2, 3, 4], [10, 20, 30, 40]], dtype=float)
    np.testing.assert_allclose(statistics.iqm(x, axis=1), [2.5, 25])
    np.testing.assert_allclose(statistics.iqm(x.T, axis=0), [2.5, 25])


# Bootstrap ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("stat", ["mean", "iqm", "median"])
def test_ci_contains_point_and_shrinks(stat):
    rng = np.random.default_rng(1)
    widths = []
    for n in (5, 50, 500):
        x = rng.normal(10.0, 2.0, size=n)
        point, lo, hi = statistics.bootstrap_ci(x, stat, n_boot=1000, seed=0)
        assert lo <= point <= hi
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2] > 0


def test_bootstrap_deterministic_and_degenerate():
    x = np.random.default_rng(2).normal(size=10)
    assert statistics.bootstrap_ci(x, "iqm", seed=3) == statistics.bootstrap_ci(x, "iqm", seed=3)
    assert statistics.bootstrap_ci(x, "iqm", seed=3) != statistics.bootstrap_ci(x, "iqm", seed=4)
    assert statistics.bootstrap_ci([42.0], "mean") == (42.0, 42.0, 42.0)  # one seed: the value itself


def test_bootstrap_is_stratified():
    # Task A scores 0, task B scores 100, two seeds each. A stratified resample always holds two runs
    # of each task, so the mean is always 50 and the interval collapses to [50, 50]. Resampling the
    # four runs as one pool instead sometimes draws e.g. three A's (mean 25) or four B's (100).
    a, b = np.zeros(2), np.full(2, 100.0)
    point, lo, hi = statistics.stratified_bootstrap([a, b], "mean", n_boot=2000, seed=0)
    assert (point, lo, hi) == (50.0, 50.0, 50.0)
    _, lo_pool, hi_pool = statistics.bootstrap_ci(np.concatenate([a, b]), "mean", n_boot=2000, seed=0)
    assert lo_pool <= 25.0 and hi_pool >= 75.0
    # Unequal strata: each keeps its own size (3 of A, 1 of B -> mean 25 every time).
    assert statistics.stratified_bootstrap([np.zeros(3), [100.0]], "mean", seed=0) == (25.0, 25.0, 25.0)


def test_bootstrap_over_curves():
    # [seeds, steps]: one interval per step, each containing the per-step estimate.
    x = np.random.default_rng(5).normal(size=(6, 4)) + np.arange(4)
    point, lo, hi = statistics.bootstrap_ci(x, "iqm", n_boot=500, seed=0)
    assert point.shape == lo.shape == hi.shape == (4,)
    np.testing.assert_allclose(point, [statistics.iqm(x[:, t]) for t in range(4)])
    assert np.all(lo <= point) and np.all(point <= hi)


# Run directories -----------------------------------------------------------------------------------


def make_run(
    path,
    *,
    env="cartpole_swingup",
    algo="ddpg",
    preset="fast",
    seed=0,
    returns=(1.0, 2.0),
    steps=None,
    summary=True,
    **overrides,
):
    """A fabricated run directory in the layout `host.rundir` describes."""
    path.mkdir(parents=True)
    config = {"env": env, "algo": algo, "preset": preset, "total_steps": 30000, "num_envs": 8}
    hparams = {"actor_lr": 3e-4, "critic_lr": 3e-4, "tau": 0.005}
    for k, v in overrides.items():
        (hparams if k in hparams else config)[k] = v
    (path / "config.json").write_text(json.dumps({"config": config, "hparams": hparams, "seed": seed}))
    steps = steps or [10000 * (i + 1) for i in range(len(returns))]
    with open(path / "metrics.jsonl", "w") as f:
        for s, r in zip(steps, returns, strict=True):
            f.write(json.dumps({"step": s, "eval/episodic_return": r, "losses/critic_loss": 0.1}) + "\n")
    if summary:
        summ = {
            "env": env,
            "algo": algo,
            "preset": preset,
            "seed": seed,
            "final_eval_return": returns[-1],
            "best_eval_return": max(returns),
            "env_steps": steps[-1],
            "train_seconds": 1.0,
            "compile_seconds": 2.0,
        }
        (path / "summary.json").write_text(json.dumps(summ))
    (path / "checkpoints" / "10000").mkdir(parents=True)
    return path


def make_sweep(root):
    # ddpg/fast on cartpole with critic_lr in {1e-3, 3e-4} x seeds 0..3, one ddpg/fast on a second
    # task, one td3 run; runs at different depths, plus an index.json.
    for lr in (1e-3, 3e-4):
        for seed in range(4):
            final = 100 * seed + (1000 if lr == 1e-3 else 0)
            make_run(
                root / f"lr{lr}" / f"s{seed}", seed=seed, critic_lr=lr, returns=[0.0, final + 50.0, final]
            )
    make_run(root / "other" / "deep" / "s0", env="pendulum", seed=0, returns=[-500.0, -100.0])
    make_run(root / "td3_s0", algo="td3", preset="td3", seed=0, returns=[5.0, 7.0], twin_critics=True)
    (root / "index.json").write_text(json.dumps({"runs": []}))


def test_find_and_group(tmp_path):
    make_sweep(tmp_path)
    paths = rundir.find_runs(tmp_path)
    assert len(paths) == 10
    groups = rp.group_runs([rp.load_run(p) for p in paths])
    labels = [(g.env, g.label, g.n) for g in groups]
    assert labels == [
        ("cartpole_swingup", "ddpg/fast critic_lr=0.0003", 4),
        ("cartpole_swingup", "ddpg/fast critic_lr=0.001", 4),
        ("cartpole_swingup", "td3/td3", 1),
        ("pendulum", "ddpg/fast critic_lr=0.0003", 1),
    ]
    assert sorted(r.seed for r in groups[1].runs) == [0, 1, 2, 3]
    # A single run directory is itself the only run.
    assert rundir.find_runs(paths[0]) == [paths[0]]


def test_a_seed_found_twice_in_one_config_is_refused_in_one_line(tmp_path, capsys):
    # A sweep and its repetition scored together: seed 0 of the same config in two directories
    # would count twice (n = 3 for two seeds). Another config's seed 0 is not a twin.
    make_run(tmp_path / "a" / "s0", seed=0)
    make_run(tmp_path / "a" / "s1", seed=1)
    make_run(tmp_path / "a" / "lr" / "s0", seed=0, critic_lr=1e-3)
    assert [g.n for g in rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path / "a")])] == [2, 1]
    make_run(tmp_path / "b" / "s0", seed=0)
    twice = r"^seed 0 of cartpole_swingup ddpg/fast critic_lr=0.0003 is in two run directories"
    with pytest.raises(cli.ConfigError, match=twice):
        rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path)])
    assert cli.main(["report", str(tmp_path), "--no-plots"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    # Records without a seed (-1) are not twins; one directory spelled two ways is one directory.
    for name in ("c1", "c2"):
        make_run(tmp_path / "c" / name, seed=-1)
    assert [g.n for g in rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path / "c")])] == [2]
    spelled = [str(tmp_path / "a"), str(tmp_path / "a" / "lr" / "..")]
    assert len(score.find_runs(spelled)) == 3


def test_a_key_newer_than_a_run_reads_as_its_default(tmp_path):
    # A run recorded before HParams.actor_preact_l2 (and Config.n_step) existed ran at their
    # defaults, 0 and 1: it groups with a run that records them, apart from one that changed them.
    for name, extra in (
        ("old", {}),
        ("zero", {"actor_preact_l2": 0.0, "n_step": 1}),
        ("on", {"actor_preact_l2": 0.01}),
    ):
        make_run(tmp_path / name, seed=len(extra))
        record = json.loads((tmp_path / name / "config.json").read_text())
        for k, v in extra.items():
            record["hparams" if k == "actor_preact_l2" else "config"][k] = v
        (tmp_path / name / "config.json").write_text(json.dumps(record))
    groups = rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path)])
    assert [(g.label, sorted(r.seed for r in g.runs)) for g in groups] == [
        ("ddpg/fast actor_preact_l2=0", [0, 2]),
        ("ddpg/fast actor_preact_l2=0.01", [1]),
    ]


def test_eval_inline_recorded_as_a_bool_reads_as_off_or_on(tmp_path):
    # config.json before eval_inline became off / on / auto held a bool: false groups with "off"
    # (and with a run that predates the key), true with "on"
    for seed, value in enumerate((False, "off", None, True, "on")):
        make_run(tmp_path / f"s{seed}", seed=seed, **({} if value is None else {"eval_inline": value}))
    groups = rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path)])
    assert [(g.label, sorted(r.seed for r in g.runs)) for g in groups] == [
        ("ddpg/fast eval_inline=off", [0, 1, 2]),
        ("ddpg/fast eval_inline=on", [3, 4]),
    ]


def test_report_table_and_plots(tmp_path, capsys):
    make_sweep(tmp_path)
    args = cli.ReportArgs(dir=str(tmp_path), n_boot=500)
    assert cli.cmd_report(args) == 0
    stdout = capsys.readouterr().out
    md = (tmp_path / "report.md").read_text()
    assert stdout == md
    data = json.loads((tmp_path / "report.json").read_text())
    c = next(c for c in data["configs"] if c["label"] == "ddpg/fast critic_lr=0.001")
    # Finals 1000, 1100, 1200, 1300: mean = median = 1150, IQM = (1100+1200)/2 = 1150; best = final+50.
    assert c["n"] == 4 and c["final"]["values"] == [1000, 1100, 1200, 1300]
    for stat in ("mean", "median", "iqm"):
        assert c["final"][stat]["point"] == pytest.approx(1150)
        assert c["best"][stat]["point"] == pytest.approx(1200)
        lo, hi = c["final"][stat]["ci"]
        assert 1000 <= lo < 1150 < hi <= 1300
    row = next(line for line in md.splitlines() if "critic_lr=0.001 " in line or "critic_lr=0.001 |" in line)
    lo, hi = c["final"]["iqm"]["ci"]
    assert f"1150.00 [{lo:.2f}, {hi:.2f}]" in row
    assert "| 4 |" in row and "1200.00 [" in row
    # n=1 configs: the value, no interval, and the note.
    td3 = next(line for line in md.splitlines() if "td3/td3" in line)
    assert "| 1 | 7.00 | 7.00 | 7.00 | 7.00 |" in td3
    assert "n=1" in md
    # Across tasks: ddpg/fast critic_lr=0.0003 ran on cartpole (finals 0..300) and pendulum (-100).
    agg = data["aggregates"]
    assert [a["label"] for a in agg] == ["ddpg/fast critic_lr=0.0003"]
    assert agg[0]["final"]["mean"]["point"] == pytest.approx((0 + 100 + 200 + 300 - 100) / 5)
    assert "## Across tasks" in md
    # Curves: one per config, one overlay for cartpole (three configs), all non-empty PNGs.
    plots = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert len(plots) == 5 and "curves_cartpole_swingup.png" in plots
    for p in (tmp_path / "plots").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 1000
    curve = c["curve"]
    assert curve["steps"] == [10000, 20000, 30000] and curve["iqm"]["point"][1] == pytest.approx(1200)
    # Deterministic: a second report is identical.
    first = (tmp_path / "report.json").read_text()
    rp.make_report(tmp_path, n_boot=500)
    assert (tmp_path / "report.json").read_text() == first


def test_single_run_and_incomplete(tmp_path):
    run = make_run(tmp_path / "run", returns=[3.0, 9.0, 6.0], summary=False)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 40000, "eval/episodic_re')  # cut short by a killed process
    out = tmp_path / "out"
    report, md = rp.make_report(run, out, n_boot=100)
    c = report["configs"][0]
    assert c["label"] == "ddpg/fast" and c["n"] == 1
    assert c["final"]["iqm"] == {"point": 6.0, "ci": [6.0, 6.0]}
    assert c["best"]["mean"]["point"] == 9.0
    assert "(incomplete)" in md and "n=1" in md
    assert (out / "report.md").is_file() and (
        out / "plots" / "curve_cartpole_swingup_ddpg_fast.png"
    ).is_file()


def test_curves_align_on_common_steps(tmp_path):
    make_run(tmp_path / "a", seed=0, returns=[1.0, 2.0, 3.0])
    make_run(tmp_path / "b", seed=1, returns=[5.0, 6.0], steps=[20000, 30000])
    report, _ = rp.make_report(tmp_path, n_boot=100, plots=False)
    curve = report["configs"][0]["curve"]
    assert curve["steps"] == [20000, 30000]
    assert curve["mean"]["point"] == pytest.approx([3.5, 4.5])  # (2+5)/2, (3+6)/2
    assert report["plots"] == []


def test_errors(tmp_path):
    from ddpg_jax.config import ConfigError

    with pytest.raises(ConfigError, match="no run directory"):
        cli.cmd_report(cli.ReportArgs(dir=str(tmp_path)))
    with pytest.raises(ConfigError, match="not a directory"):
        cli.cmd_report(cli.ReportArgs(dir=str(tmp_path / "missing")))


def test_cli(tmp_path, capsys):
    make_run(tmp_path / "run", returns=[3.0, 9.0])
    out = tmp_path / "elsewhere"
    assert cli.main(["report", str(tmp_path / "run"), "--out", str(out), "--no-plots"]) == 0
    assert "| cartpole_swingup | ddpg/fast | 1 | 9.00 |" in capsys.readouterr().out
    assert (out / "report.json").is_file() and not (out / "plots").exists()
    assert cli.main(["report", str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_time_to_a_return_and_stability_by_hand(tmp_path, capsys):
    """R = 800. Seed 0 first reaches it at 20 K and its later evaluations' median is 790 (0.9875 R:
    stable); seed 1 at 10 K, later median 550 (0.6875 R: not); seed 2 never; seed 3 at 20 K with
    nothing after (undecided). Reached 3/4; median env steps of 20 K, 10 K, ∞, 20 K is 20 K; stable
    1 of the 2 decided; wall seconds are those logged at the step (step / 1000 + 5)."""
    returns = {0: [100, 820, 700, 790, 810], 1: [850, 500, 600], 2: [100, 200], 3: [100, 900]}
    for seed, rs in returns.items():
        path = make_run(tmp_path / f"s{seed}", seed=seed, returns=rs)
        with open(path / "metrics.jsonl", "w") as f:
            for i, r in enumerate(rs):
                step = 10_000 * (i + 1)
                line = {"step": step, "eval/episodic_return": r, "charts/wall_seconds": step / 1000 + 5}
                f.write(json.dumps(line) + "\n")
    assert thresholds.time_to_score(np.array(returns[0], float), 800.0) == {
        "index": 1,
        "later_ratio": 790 / 800,
        "stable": True,
    }
    (group,) = rp.group_runs([rp.load_run(p) for p in rundir.find_runs(tmp_path)])
    t = thresholds.summary(group.runs, 800.0)
    assert (t["reached"], t["stable"], t["decided"]) == (3, 1, 2)
    assert t["median_env_steps"] == 20_000 and t["median_wall_seconds"] == 25.0
    per_seed = [(p["env_steps"], p["wall_seconds"], p["later_ratio"], p["stable"]) for p in t["per_seed"]]
    assert per_seed == [
        (20_000, 25.0, 790 / 800, True),
        (10_000, 15.0, 550 / 800, False),
        (None, None, None, None),
        (20_000, 25.0, None, None),
    ]
    assert cli.main(["report", str(tmp_path), "--no-plots", "--threshold", "cartpole_swingup=800"]) == 0
    out = capsys.readouterr().out
    assert "| cartpole_swingup | ddpg/fast | 800 | 3/4 | 20000 | 25.0 | 1/2 |" in out
    assert "| cartpole_swingup | ddpg/fast | 1 | 10000 | 15.0 | 0.688 | 850.0 |" in out
    assert cli.main(["report", str(tmp_path), "--no-plots", "--threshold", "cheetah_run=600"]) == 0
    assert "Time to a return" not in capsys.readouterr().out  # another task's threshold
    assert cli.main(["report", str(tmp_path), "--threshold", "fast"]) == 2
    assert "--threshold 'fast'" in capsys.readouterr().err
