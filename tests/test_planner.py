"""iLQG MPC anchors (`ddpg_jax.host.planner`) and normalised scores (`ddpg_jax.host.score`)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from ddpg_jax.config import Config, HParams
from ddpg_jax.control import costs
from ddpg_jax.host import planner, rundir, score
from ddpg_jax.host.rundir import write_json

STEPS = 300  # 6 s of pendulum time (dt 0.02): from hanging the weak motor needs several swings
EPISODES = 4


@pytest.fixture(scope="module")
def pendulum():
    import envs

    return envs.make("pendulum_swingup")


@pytest.fixture(scope="module")
def batched(pendulum):
    """One compile, EPISODES episodes: (returns, first initial states)."""
    return planner.plan_returns(pendulum, EPISODES, jax.random.key(1), steps=STEPS)


def test_planner_swings_pendulum_up_far_above_random(pendulum, batched):
    rand = planner.random_returns(pendulum, 100, jax.random.key(2), steps=STEPS)
    assert rand.shape == (100,) and batched.shape == (EPISODES,)
    # Measured (CPU, 300 steps): random mean 0.6 (std 3.4); planner [30, 238, 0, 300], mean 142 — the
    # zero is an episode that starts hanging and is still pumping at 6 s (it swings up in a full episode).
    assert rand.mean() < 5.0
    assert batched.mean() > 100.0, batched
    assert batched.max() > 200.0, batched


def test_batched_episodes_equal_solo(pendulum, batched):
    # Episode i of the batch starts from init(split(key, EPISODES)[i]); rerun it alone via a 1-batch.
    keys = jax.random.split(jax.random.key(1), EPISODES)
    settings = costs.settings_for("pendulum_swingup")
    x0 = jax.vmap(pendulum.model.init)(keys)[1:2]
    solo, _ = planner.compiled_episodes(pendulum, settings, STEPS, x0.shape, x0.dtype)(x0)
    np.testing.assert_allclose(float(solo[0]), batched[1], atol=2.0)


# ------------------------------------------------------------------------------------------------
# Scores: arithmetic on fabricated files


def _run(path, env, final, best, seed):
    path.mkdir(parents=True)
    rundir.write_config(path, Config(env=env), HParams(), seed)
    write_json(
        path / "summary.json",
        {"env": env, "final_eval_return": final, "best_eval_return": best, "seed": seed},
    )


def _anchors(path, task, ilqg, random, name="anchors.json"):
    path.mkdir(parents=True, exist_ok=True)
    rec = {
        "planner": {"mean": ilqg, "std": 1.0, "episodes": 4},
        "random": {"mean": random, "std": 1.0, "episodes": 100},
    }
    write_json(path / name, {"format": planner.ANCHORS_FORMAT, "tasks": {task: rec}})


def test_score_arithmetic_by_hand(tmp_path):
    _anchors(tmp_path / "anc", "cartpole_swingup", 90.0, 10.0)
    _anchors(tmp_path / "anc", "pendulum_swingup", 210.0, 10.0, name="p.json")
    _run(tmp_path / "sweep" / "a" / "s0", "cartpole_swingup", 50.0, 70.0, 0)  # (50-10)/80 = 0.5, 0.75
    _run(tmp_path / "sweep" / "a" / "s1", "cartpole_swingup", 30.0, 90.0, 1)  # 0.25, 1.0
    _run(tmp_path / "sweep" / "b" / "s0", "pendulum_swingup", 110.0, 110.0, 0)  # 0.5
    result = score.score_runs(score.find_runs([tmp_path / "sweep"]), score.load_anchors([tmp_path / "anc"]))
    assert [r["final_score"] for r in result["runs"]] == [0.5, 0.25, 0.5]
    c = result["tasks"]["cartpole_swingup"]
    assert c["seeds"] == 2
    assert c["final_score_avg"] == pytest.approx(0.375) and c["final_score_best"] == pytest.approx(0.5)
    assert c["best_score_avg"] == pytest.approx(0.875) and c["best_score_best"] == pytest.approx(1.0)
    assert result["tasks"]["pendulum_swingup"]["final_score_avg"] == pytest.approx(0.5)
    assert score.normalise(50.0, 10.0, 90.0) == 0.5


def _cli(argv, capsys):
    from ddpg_jax import cli

    try:
        code = cli.main(argv)
    except SystemExit as exit:
        code = exit.code
    out = capsys.readouterr()
    return code, out.out, out.err.strip()


def test_score_cli_table_and_json(tmp_path, capsys):
    _anchors(tmp_path / "anc", "cartpole_swingup", 90.0, 10.0)
    _run(tmp_path / "runs" / "s0", "cartpole_swingup", 50.0, 70.0, 0)
    code, out, _ = _cli(["score", str(tmp_path / "runs"), "--anchors", str(tmp_path / "anc")], capsys)
    assert code == 0 and "cartpole_swingup" in out and "0.500" in out
    code, out, _ = _cli(
        ["score", str(tmp_path / "runs"), "--anchors", str(tmp_path / "anc"), "--json"], capsys
    )
    assert code == 0 and json.loads(out)["tasks"]["cartpole_swingup"]["final_score_avg"] == 0.5


def test_missing_anchors_exit_2_one_line(tmp_path, capsys):
    _anchors(tmp_path / "anc", "cartpole_swingup", 90.0, 10.0)
    _run(tmp_path / "runs" / "s0", "walker_walk", 50.0, 70.0, 0)
    code, _, err = _cli(["score", str(tmp_path / "runs"), "--anchors", str(tmp_path / "anc")], capsys)
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert "walker_walk" in err and "ddpg-jax plan --env walker_walk" in err


def test_plan_cli_writes_anchors(tmp_path, capsys):
    out = tmp_path / "anchors"
    # same episodes and steps as `batched`: reuses its compile
    argv = ["plan", "--env", "pendulum_swingup", "--episodes", str(EPISODES), "--random-episodes", "100"]
    code, stdout, err = _cli([*argv, "--steps", str(STEPS), "--out", str(out)], capsys)
    assert code == 0, err
    data = json.loads((out / "anchors.json").read_text())
    rec = data["tasks"]["pendulum_swingup"]
    assert rec["episode_steps"] == STEPS and rec["full_episode"] is False
    assert rec["planner"]["episodes"] == EPISODES and rec["random"]["episodes"] == 100
    for k in ("mean", "std", "settings", "wall_seconds_per_control_step"):
        assert k in rec["planner"]
    assert {"mean", "std"} <= set(rec["random"]) and "device" in rec
    assert rec["planner"]["settings"]["horizon_steps"] == 25
    # and `score` reads what `plan` wrote
    assert "pendulum_swingup" in score.load_anchors([out])
