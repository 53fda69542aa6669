"""Tests of ddpg_jax.replay against hand-derived contents and a naive list-based reference.

Observations encode where they came from, so every stored value is checkable by hand: the obs an
env acts on at global step g has value v = 10·g + e (env e) unless the env was just reset, when it
is -v; the pre-reset obs after step g is 10·(g+1) + e; reward = 100·g + e. An obs vector is
v + 0.25·[0, 1, …, O-1] (exact in float32).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.replay import (
    StepBatch,
    bytes_per_transition,
    make_flat_replay,
    make_replay,
    side_ring_slots,
    transition_spec,
)
from ddpg_jax.types import Transition


def _vec(v: float, dim: int) -> np.ndarray:
    return np.float32(v) + np.float32(0.25) * np.arange(dim, dtype=np.float32)


def simulate(num_envs, obs_dim, act_dim, steps, episode_length, terminate):
    """Step fake envs; return stacked StepBatch [T, E, ...] and the reference transitions.

    `terminate(g, e) -> bool` decides terminations; truncation happens when an episode reaches
    episode_length steps. Reference: `ref[(g, e)]` is the Transition the buffer must return, with a
    terminated row's next_obs being the env's reset obs (what make_replay documents).
    """
    cur = [_vec(-e, obs_dim) for e in range(num_envs)]  # initial reset obs, value -(10·0 + e)
    since_reset = [0] * num_envs
    fields = {k: [] for k in StepBatch._fields}
    ref = {}
    for g in range(steps):
        row = {k: [] for k in StepBatch._fields}
        for e in range(num_envs):
            since_reset[e] += 1
            term = bool(terminate(g, e))
            trunc = since_reset[e] == episode_length
            nxt = _vec(10 * (g + 1) + e, obs_dim)
            rst = _vec(-(10 * (g + 1) + e), obs_dim) if (term or trunc) else nxt
            if term or trunc:
                since_reset[e] = 0
            act = _vec(10 * g + e + 0.5, act_dim)
            rew, disc = np.float32(100 * g + e), np.float32(0.0 if term else 1.0)
            for k, x in zip(StepBatch._fields, (cur[e], act, rew, disc, nxt, rst, trunc, term), strict=True):
                row[k].append(x)
            ref[(g, e)] = Transition(cur[e], act, rew, disc, rst if term else nxt)
            cur[e] = rst
        for k in StepBatch._fields:
            fields[k].append(np.stack(row[k]))
    return StepBatch(**{k: jnp.asarray(np.stack(v)) for k, v in fields.items()}), ref


@functools.cache
def _jitted(replay):
    """Jitted add and key-vmapped sample, compiled once per buffer (functions hash by identity)."""
    return jax.jit(replay.add), jax.jit(jax.vmap(replay.sample, (None, 0)))


def scan_fill(replay, steps: StepBatch):
    """Add all steps inside a jitted lax.scan (the trainer's usage)."""
    return jax.jit(lambda s: jax.lax.scan(lambda st, b: (replay.add(st, b), None), s, steps)[0])(
        replay.init()
    )


def fill(replay, steps: StepBatch, n: int | None = None):
    """Add the first n steps, one jitted add per step."""
    add = _jitted(replay)[0]
    state = replay.init()
    for t in range(steps.reward.shape[0] if n is None else n):
        state = add(state, jax.tree.map(lambda x, t=t: x[t], steps))
    return state


def decode(tr: Transition, num_envs: int) -> tuple[np.ndarray, np.ndarray]:
    """(global step g, env e) of transitions, from reward = 100·g + e."""
    r = np.asarray(tr.reward).astype(np.int64)
    return r // 100, r % 100


def as_tuples(tr: Transition) -> list[tuple]:
    leaves = [np.asarray(x).reshape(np.shape(x)[0], -1) for x in tr]
    return [tuple(np.concatenate([x[i] for x in leaves]).tolist()) for i in range(leaves[0].shape[0])]


def ref_tuples(ref, keys) -> list[tuple]:
    return [tuple(np.concatenate([np.ravel(x) for x in ref[k]]).tolist()) for k in keys]


def many_samples(replay, state, n_keys: int, seed: int = 0) -> Transition:
    keys = jax.random.split(jax.random.key(seed), n_keys)
    out = _jitted(replay)[1](state, keys)
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), out)


# E=3 envs, R=8 rows (capacity 26 rounds down to 24), L=5; env 1 terminates at g ≡ 3 (mod 7).
E, O, A, ROWS, L = 3, 2, 2, 8, 5


def _term(g, e):
    return e == 1 and g % 7 == 3


def test_wrap_around_exact_contents():
    replay = make_replay(26, E, O, A, batch_size=8, episode_length=L)
    steps, ref = simulate(E, O, A, 27, L, _term)
    for n in (3, 27):  # before the ring fills, and after it wrapped three times
        state = fill(replay, steps, n)
        kept = min(n, ROWS - 1)  # rows-1 complete rows per env once full
        assert int(replay.size(state)) == kept * E
        dump = jax.tree.map(np.asarray, replay.get(state, jnp.arange(kept * E)))
        g, e = decode(dump, E)
        np.testing.assert_array_equal(g, np.repeat(np.arange(n - kept, n), E))  # oldest first, in order
        np.testing.assert_array_equal(e, np.tile(np.arange(E), kept))
        for i, (gi, ei) in enumerate(zip(g, e, strict=True)):
            want = ref[(gi, ei)]
            # By hand: obs value ±(10g+e), next_obs 10(g+1)+e unless terminated (then -(10(g+1)+e)).
            assert abs(float(dump.obs[i, 0])) == 10 * gi + ei
            terminated = _term(gi, ei)
            assert float(dump.discount[i]) == (0.0 if terminated else 1.0)
            assert float(dump.next_obs[i, 0]) == (-1 if terminated else 1) * (10 * (gi + 1) + ei)
            np.testing.assert_array_equal(np.asarray(dump.obs[i]), want.obs)
            np.testing.assert_array_equal(np.asarray(dump.action[i]), want.action)
            np.testing.assert_array_equal(np.asarray(dump.next_obs[i]), want.next_obs)


def test_samples_only_complete_rows():
    replay = make_replay(24, E, O, A, batch_size=24, episode_length=L)
    steps, _ = simulate(E, O, A, 27, L, _term)
    empty = replay.sample(replay.init(), jax.random.key(0))  # documented: finite zeros, size 0
    assert int(replay.size(replay.init())) == 0 and all(bool(jnp.all(x == 0)) for x in empty)
    for n in (1, 3, 7, 8, 9, 27):
        state = fill(replay, steps, n)
        kept = min(n, ROWS - 1)
        g, e = decode(many_samples(replay, state, 64), E)  # 1536 draws over <= 21 cells
        assert g.min() == n - kept and g.max() == n - 1  # never the newest (partial) row or overwritten
        assert len(set(zip(g.tolist(), e.tolist(), strict=True))) == kept * E  # and all of them


@pytest.mark.parametrize("episode_length", [1, 3, 7, 8, 20])
def test_truncation_keeps_exact_pre_reset_obs(episode_length):
    # 100 steps through an 8-row ring: many episodes and side-ring laps. K = ceil(8/L) + 1.
    replay = make_replay(ROWS * E, E, O, A, batch_size=8, episode_length=episode_length)
    steps, ref = simulate(E, O, A, 100, episode_length, _term)
    state = fill(replay, steps)
    assert state.final_obs.shape[0] == -(-ROWS // episode_length) + 1
    dump = jax.tree.map(np.asarray, replay.get(state, jnp.arange(int(replay.size(state)))))
    g, e = decode(dump, E)
    trunc = np.asarray(steps.truncated)[g, e] & ~np.asarray(steps.terminated)[g, e]
    # The run laps the K-slot side ring (env 0 never terminates: 100 // L truncations); the
    # kept window holds truncated rows whenever L < 8.
    assert int(steps.truncated[:, 0].sum()) == 100 // episode_length > state.final_obs.shape[0]
    assert trunc.sum() > 0 or episode_length >= ROWS
    # Truncated rows: next_obs is the positive pre-reset obs 10(g+1)+e, not the reset obs -(…).
    np.testing.assert_array_equal(np.asarray(dump.next_obs[trunc, 0]), 10 * (g[trunc] + 1) + e[trunc])
    np.testing.assert_array_equal(np.asarray(dump.discount[trunc]), 1.0)
    terminated = np.asarray(steps.terminated)[g, e]
    np.testing.assert_array_equal(np.asarray(dump.discount[terminated]), 0.0)
    assert as_tuples(dump) == ref_tuples(ref, list(zip(g.tolist(), e.tolist(), strict=True)))


def test_matches_list_reference():
    num_envs, obs_dim, act_dim, rows, ep_len, steps_n = 4, 3, 2, 16, 6, 100
    rng = np.random.default_rng(0)
    term_table = rng.random((steps_n, num_envs)) < 0.08
    replay = make_replay(rows * num_envs, num_envs, obs_dim, act_dim, batch_size=64, episode_length=ep_len)
    steps, ref = simulate(num_envs, obs_dim, act_dim, steps_n, ep_len, lambda g, e: term_table[g, e])
    state = fill(replay, steps)
    # Naive reference: a list of every transition, keep the last rows-1 per env.
    keep = [(g, e) for g in range(steps_n - (rows - 1), steps_n) for e in range(num_envs)]
    dump = jax.tree.map(np.asarray, replay.get(state, jnp.arange(int(replay.size(state)))))
    assert as_tuples(dump) == ref_tuples(ref, keep)
    sampled = as_tuples(many_samples(replay, state, 64))  # 4096 draws over 60 transitions
    assert set(sampled) == set(ref_tuples(ref, keep))


def test_sampling_is_uniform_chi_square():
    # E=4, R=9: after 20 adds the ring has wrapped (insert = 20 mod 9 = 2) and holds 8·4 = 32 cells.
    # 1000 keys × batch 32 = 32000 draws: expected 1000 per cell. Pearson χ² has 31 dof;
    # P(χ²_31 > 61.10) = 0.001 (scipy.stats.chi2.ppf(0.999, 31) = 61.098). Before fill (5 adds,
    # 20 cells, expected 1600): χ²_19 threshold 43.82 (= chi2.ppf(0.999, 19)).
    num_envs, rows = 4, 9
    replay = make_replay(rows * num_envs, num_envs, O, A, batch_size=32, episode_length=4)
    steps, _ = simulate(num_envs, O, A, 20, 4, lambda g, e: False)
    for n, cells, threshold in ((20, 32, 61.10), (5, 20, 43.82)):
        state = fill(replay, steps, n)
        g, e = decode(many_samples(replay, state, 1000, seed=1), num_envs)
        counts = np.zeros((n, num_envs))  # IndexError if a row >= n (never added) was drawn
        np.add.at(counts, (g, e), 1)
        counts = counts[n - cells // num_envs :].ravel()
        assert counts.sum() == 32000 and counts.size == cells
        expected = 32000 / cells
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        assert chi2 < threshold, (n, chi2)


def test_validation_errors():
    with pytest.raises(ValueError, match="capacity=5 must be >= 2 \\* num_envs = 6"):
        make_replay(5, 3, O, A, batch_size=2, episode_length=L)
    with pytest.raises(ValueError, match="batch_size=25 must be <= capacity=24"):
        make_replay(24, 3, O, A, batch_size=25, episode_length=L)
    for bad in ({"capacity": 0}, {"num_envs": -1}, {"obs_dim": 0}, {"episode_length": 0}, {"act_dim": 1.5}):
        kwargs = dict(capacity=24, num_envs=3, obs_dim=O, act_dim=A, batch_size=4, episode_length=L) | bad
        with pytest.raises(ValueError, match=f"{next(iter(bad))}=.* must be a positive int"):
            make_replay(**kwargs)
    replay = make_replay(24, 3, O, A, batch_size=4, episode_length=L)
    steps, _ = simulate(2, O, A, 1, L, _term)  # 2 envs into a 3-env buffer
    with pytest.raises(ValueError, match="StepBatch.obs has shape \\(2, 2\\), expected \\(3, 2\\)"):
        replay.add(replay.init(), jax.tree.map(lambda x: x[0], steps))
    assert side_ring_slots(8, 5) == 3 and side_ring_slots(10, 5) == 3 and side_ring_slots(8, 1) == 9


def test_jit_equals_eager_and_traces_once():
    replay = make_replay(24, E, O, A, batch_size=8, episode_length=L)
    steps, _ = simulate(E, O, A, 11, L, _term)  # 11 > 8 rows: wraps
    eager = replay.init()
    for t in range(11):
        eager = replay.add(eager, jax.tree.map(lambda x, t=t: x[t], steps))
    jitted = scan_fill(replay, steps)
    jax.tree.map(np.testing.assert_array_equal, eager, jitted)
    jax.tree.map(np.testing.assert_array_equal, eager, fill(replay, steps))
    key = jax.random.key(3)
    jax.tree.map(
        np.testing.assert_array_equal, replay.sample(eager, key), jax.jit(replay.sample)(jitted, key)
    )

    traces = []
    add = jax.jit(lambda s, b: (traces.append(1), replay.add(s, b))[1])
    state = add(replay.init(), jax.tree.map(lambda x: x[0], steps))
    add(state, jax.tree.map(lambda x: x[1], steps))
    assert len(traces) == 1


def test_vmap_over_two_buffers():
    replay = make_replay(24, E, O, A, batch_size=8, episode_length=L)
    steps_a, _ = simulate(E, O, A, 19, L, _term)
    steps_b, _ = simulate(E, O, A, 19, 3, lambda g, e: (g + e) % 5 == 0)
    solo = [fill(replay, s) for s in (steps_a, steps_b)]
    both_steps = jax.tree.map(lambda a, b: jnp.stack([a, b], axis=1), steps_a, steps_b)  # [T, 2, E, ...]
    init = jax.vmap(lambda _: replay.init())(jnp.arange(2))
    both = jax.jit(
        lambda s: jax.lax.scan(lambda st, b: (jax.vmap(replay.add)(st, b), None), s, both_steps)[0]
    )(init)
    keys = jax.random.split(jax.random.key(0), 2)
    samples = jax.jit(jax.vmap(replay.sample))(both, keys)
    for i in range(2):
        jax.tree.map(np.testing.assert_array_equal, jax.tree.map(lambda x, i=i: x[i], both), solo[i])
        jax.tree.map(
            np.testing.assert_array_equal,
            jax.tree.map(lambda x, i=i: x[i], samples),
            replay.sample(solo[i], keys[i]),
        )


def test_bytes_per_transition():
    # O=17, A=6, L=1000: 4·(17+6+2) + 4 + 4·17/1000 = 104.068 (vs 4·(2·17+6+2) = 168 storing next_obs).
    assert bytes_per_transition(17, 6, 1000) == pytest.approx(104.068)
    state = make_replay(1000 * 4, 4, 17, 6, batch_size=4, episode_length=1000).init()
    nbytes = sum(x.nbytes for x in jax.tree.leaves(state))
    assert nbytes / 4000 == pytest.approx(bytes_per_transition(17, 6, 1000), rel=0.01)


# ---- n-step ----
# make_replay(24, E, ..., n_step=3) after 7 adds: R=8, filled=7, oldest row 0, so idx = 3·g + e and the
# newest complete row is g=6. Env 1 terminates at g=3; envs 0 and 2 truncate at g=4 (L=5). γ = 0.5, so
# every sum below is exact in float32; r(g, e) = 100·g + e.


def _nstep_cells(cells, n_fill=7, n_step=3, gamma=0.5):
    """get() of the (g, e) cells after n_fill adds (oldest row 0 for n_fill <= 7; wrapped for n_fill > 8)."""
    replay = make_replay(ROWS * E, E, O, A, batch_size=8, episode_length=L, n_step=n_step)
    state = fill(replay, simulate(E, O, A, n_fill, L, _term)[0])
    oldest_g = n_fill - min(n_fill, ROWS - 1)
    idx = jnp.asarray([(g - oldest_g) * E + e for g, e in cells])
    out = jax.tree.map(np.asarray, jax.jit(replay.get)(state, idx, gamma))
    np.testing.assert_array_equal(np.abs(out.obs[:, 0]), [10 * g + e for g, e in cells])  # row t's own obs
    np.testing.assert_array_equal(out.action[:, 0], [10 * g + e + 0.5 for g, e in cells])
    return out


def test_n_step_window_with_termination():
    # (1, 1): rows 1, 2, 3, row 3 terminates: 101 + 0.5·201 + 0.25·301 = 276.75, discount 0.25·0.
    # (2, 1): stops at the terminated row 3 (m=2, row 4 is the next episode): 201 + 0.5·301 = 351.5.
    # (3, 1): m=1, the 1-step transition. next_obs: row 3's, the reset obs -(10·4 + 1) = -41.
    out = _nstep_cells([(1, 1), (2, 1), (3, 1)])
    np.testing.assert_array_equal(out.reward, [276.75, 351.5, 301.0])
    np.testing.assert_array_equal(out.discount, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(out.next_obs, np.stack([_vec(-41, O)] * 3))


def test_n_step_window_with_truncation():
    # (3, 0): rows 3, 4 (truncated at 4, m=2): 300 + 0.5·400 = 500, discount γ^1 = 0.5, next_obs the
    # pre-reset obs +50 (the obs slot of row 5 holds the reset obs -50).
    # (2, 2): rows 2, 3, 4 (m=3): 202 + 0.5·302 + 0.25·402 = 453.5, discount γ^2 = 0.25, next_obs +52.
    out = _nstep_cells([(3, 0), (2, 2)])
    np.testing.assert_array_equal(out.reward, [500.0, 453.5])
    np.testing.assert_array_equal(out.discount, [0.5, 0.25])
    np.testing.assert_array_equal(out.next_obs, np.stack([_vec(50, O), _vec(52, O)]))


def test_n_step_window_cut_by_newest_complete_row():
    # Unwrapped, newest complete g=6: (5, 0): rows 5, 6: 500 + 0.5·600 = 800, discount 0.5, next_obs
    # the partial row 7's obs slot, +70. (6, 2): m=1: 602, discount 1, next_obs +72.
    out = _nstep_cells([(5, 0), (6, 2)])
    np.testing.assert_array_equal(out.reward, [800.0, 602.0])
    np.testing.assert_array_equal(out.discount, [0.5, 1.0])
    np.testing.assert_array_equal(out.next_obs, np.stack([_vec(70, O), _vec(72, O)]))
    # Wrapped (10 adds, insert row 2, newest complete g=9): (9, 1)'s window would run into the partial
    # row (g=10) and the oldest (g=3, a termination): m=1, 901, discount 1, next_obs +101.
    # (7, 1): rows 7, 8 (env 1 truncates at g=8, 5 steps after its g=3 reset): 701 + 400.5 = 1101.5.
    out = _nstep_cells([(9, 1), (7, 1)], n_fill=10, n_step=5)
    np.testing.assert_array_equal(out.reward, [901.0, 1101.5])
    np.testing.assert_array_equal(out.discount, [1.0, 0.5])
    np.testing.assert_array_equal(out.next_obs, np.stack([_vec(101, O), _vec(91, O)]))


def test_n_step_window_without_episode_end():
    # (1, 2): rows 1, 2, 3: 102 + 0.5·202 + 0.25·302 = 278.5, discount γ^2·1 = 0.25, next_obs obs[4] = +42.
    # (0, 0): 0 + 0.5·100 + 0.25·200 = 100, next_obs +30. Wrapped (10 adds, oldest g=3 in ring row 3),
    # γ=0.25: (6, 0) sums g=6, 7, 8 in ring rows 6, 7, 0 (env 0 truncates at g=9):
    # 600 + 0.25·700 + 0.0625·800 = 825, discount γ^2 = 0.0625, next_obs obs of g=9, +90.
    out = _nstep_cells([(1, 2), (0, 0)])
    np.testing.assert_array_equal(out.reward, [278.5, 100.0])
    np.testing.assert_array_equal(out.discount, [0.25, 0.25])
    np.testing.assert_array_equal(out.next_obs, np.stack([_vec(42, O), _vec(30, O)]))
    out = _nstep_cells([(6, 0)], n_fill=10, gamma=0.25)
    np.testing.assert_array_equal(out.reward, [825.0])
    np.testing.assert_array_equal(out.discount, [0.0625])
    np.testing.assert_array_equal(out.next_obs, [_vec(90, O)])


def nstep_reference(steps, ref, keep, n, gamma, newest):
    """Naive n-step transitions of cells `keep`: walk forward, stop after an end or at row `newest`."""
    ended = np.asarray(steps.terminated) | np.asarray(steps.truncated)
    out, lengths = [], []
    for g, e in keep:
        reward, m = 0.0, 0
        while m < n and g + m <= newest:
            reward += gamma**m * float(ref[(g + m, e)].reward)
            m += 1
            if ended[g + m - 1, e]:
                break
        last = ref[(g + m - 1, e)]
        out.append(
            (
                ref[(g, e)].obs,
                ref[(g, e)].action,
                reward,
                gamma ** (m - 1) * float(last.discount),
                last.next_obs,
            )
        )
        lengths.append(m)
    return Transition(*(np.stack(x) for x in zip(*out, strict=True))), np.asarray(lengths)


@pytest.mark.parametrize("n_step", [2, 3, 5])
def test_n_step_matches_naive_reference(n_step):
    num_envs, obs_dim, act_dim, rows, ep_len, steps_n = 4, 3, 2, 16, 6, 100
    rng = np.random.default_rng(n_step)
    term_table = rng.random((steps_n, num_envs)) < 0.15
    replay = make_replay(
        rows * num_envs, num_envs, obs_dim, act_dim, batch_size=64, episode_length=ep_len, n_step=n_step
    )
    steps, ref = simulate(num_envs, obs_dim, act_dim, steps_n, ep_len, lambda g, e: term_table[g, e])
    state = fill(replay, steps)  # 100 adds through 16 rows: wrapped, insert row 100 mod 16 = 4
    keep = [(g, e) for g in range(steps_n - (rows - 1), steps_n) for e in range(num_envs)]
    traces = []
    get = jax.jit(lambda s, i, gamma: (traces.append(1), replay.get(s, i, gamma))[1])
    for gamma in (0.9, 0.37):
        dump = jax.tree.map(np.asarray, get(state, jnp.arange(int(replay.size(state))), gamma))
        want, lengths = nstep_reference(steps, ref, keep, n_step, gamma, newest=steps_n - 1)
        assert set(lengths.tolist()) == set(range(1, n_step + 1))  # every window length occurs
        for field in ("obs", "action", "next_obs"):
            np.testing.assert_array_equal(getattr(dump, field), getattr(want, field))
        np.testing.assert_allclose(dump.reward, want.reward, rtol=1e-6)
        np.testing.assert_allclose(dump.discount, want.discount, rtol=1e-6)
        # Sampled transitions are dump rows: obs value ±(10g + e) names the cell.
        keys = jax.random.split(jax.random.key(1), 8)
        sampled = jax.jit(jax.vmap(replay.sample, (None, 0, None)))(state, keys, gamma)
        cell = np.abs(np.asarray(sampled.obs[..., 0])).astype(np.int64).ravel()
        at = (cell // 10 - keep[0][0]) * num_envs + cell % 10
        for got, full in zip(sampled, dump, strict=True):
            np.testing.assert_allclose(
                np.asarray(got).reshape(at.size, -1), full[at].reshape(at.size, -1), rtol=1e-6
            )
    assert len(traces) == 1  # gamma is traced: a new γ does not recompile
    # Windows ended by a termination, by a truncation, and cut by the newest row all occur.
    last = [(g + m - 1, e) for (g, e), m in zip(keep, lengths, strict=True)]
    trunc = np.asarray(steps.truncated)
    assert any(term_table[c] for c in last) and any(trunc[c] for c in last)
    cut = [c[0] == steps_n - 1 and not (term_table[c] or trunc[c]) for c in last]
    assert any(k and m < n_step for k, m in zip(cut, lengths, strict=True))


def test_n_step_one_is_bitwise_the_one_step_buffer():
    rng = np.random.default_rng(0)
    term_table = rng.random((30, E)) < 0.15
    steps, ref = simulate(E, O, A, 30, L, lambda g, e: term_table[g, e])
    plain = make_replay(ROWS * E, E, O, A, batch_size=16, episode_length=L)
    one = make_replay(ROWS * E, E, O, A, batch_size=16, episode_length=L, n_step=1)
    state = fill(plain, steps)
    idx, key = jnp.arange(int(plain.size(state))), jax.random.key(4)
    want_get, want_sample = plain.get(state, idx), jax.jit(plain.sample)(state, key)
    keep = [(g, e) for g in range(30 - (ROWS - 1), 30) for e in range(E)]
    assert as_tuples(want_get) == ref_tuples(ref, keep)  # exact 1-step contents
    for gamma in (None, 0.9, jnp.float32(0.5)):
        jax.tree.map(np.testing.assert_array_equal, one.get(state, idx, gamma), want_get)
        jax.tree.map(np.testing.assert_array_equal, jax.jit(one.sample)(state, key, gamma), want_sample)
    # gamma adds no ops: the traced program is the plain buffer's.
    jaxpr = str(jax.make_jaxpr(lambda s, k: one.sample(s, k, 0.9))(state, key))
    assert jaxpr == str(jax.make_jaxpr(plain.sample)(state, key))


def test_n_step_validation_and_vmap():
    kwargs = dict(capacity=24, num_envs=3, obs_dim=O, act_dim=A, batch_size=4, episode_length=L)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match=f"^n_step={bad!r} must be a positive int$"):
            make_replay(**kwargs, n_step=bad)
    replay = make_replay(**kwargs, n_step=3)
    state = replay.init()
    with pytest.raises(ValueError, match="^n_step=3 needs gamma \\(the agents' discount\\), got None$"):
        replay.get(state, jnp.arange(3))
    with pytest.raises(ValueError, match="^n_step=3 needs gamma"):
        jax.jit(replay.sample)(state, jax.random.key(0))
    assert replay.init().obs.nbytes == make_replay(**kwargs).init().obs.nbytes  # no new storage
    assert jax.tree.map(jnp.shape, state) == jax.tree.map(jnp.shape, make_replay(**kwargs).init())
    # vmap over two buffers and two γ inside a scan-filled state equals each solo buffer.
    steps_a, _ = simulate(E, O, A, 19, L, _term)
    steps_b, _ = simulate(E, O, A, 19, 3, lambda g, e: (g + e) % 5 == 0)
    both_steps = jax.tree.map(lambda a, b: jnp.stack([a, b], axis=1), steps_a, steps_b)
    init = jax.vmap(lambda _: replay.init())(jnp.arange(2))
    both = jax.jit(
        lambda s: jax.lax.scan(lambda st, b: (jax.vmap(replay.add)(st, b), None), s, both_steps)[0]
    )(init)
    gammas, idx = jnp.asarray([0.5, 0.9]), jnp.arange(21)
    out = jax.jit(jax.vmap(replay.get, (0, None, 0)))(both, idx, gammas)
    for i, steps in enumerate((steps_a, steps_b)):
        solo = replay.get(scan_fill(replay, steps), idx, float(gammas[i]))
        jax.tree.map(lambda x, y, i=i: np.testing.assert_allclose(x[i], y, rtol=1e-6), out, solo)


# ---- flat replay ----


def _items(start: int, n: int) -> Transition:
    """Items labelled k in [start, start+n): every leaf holds k."""
    k = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(
        obs=jnp.tile(k[:, None], (1, 3)),
        action=jnp.tile(k[:, None], (1, 2)),
        reward=k,
        discount=k,
        next_obs=jnp.tile(k[:, None], (1, 3)) + 0.5,
    )


def test_flat_wrap_around_straddles_end():
    flat = make_flat_replay(10, 10, obs_dim=3, act_dim=2)
    add = _jitted(flat)[0]
    state = add(flat.init(), _items(0, 4))
    assert int(flat.size(state)) == 4
    samples = many_samples(flat, state, 32)
    assert set(np.asarray(samples.reward).tolist()) == {0.0, 1.0, 2.0, 3.0}  # only the filled slots
    state = add(add(state, _items(4, 4)), _items(8, 4))  # third batch writes slots 8, 9, 0, 1
    assert int(state.insert) == 2 and int(flat.size(state)) == 10
    np.testing.assert_array_equal(np.asarray(state.data.reward), [10, 11, 2, 3, 4, 5, 6, 7, 8, 9])
    dump = flat.get(state, jnp.arange(10))
    np.testing.assert_array_equal(np.asarray(dump.reward), np.arange(2, 12))  # oldest first
    np.testing.assert_array_equal(np.asarray(dump.next_obs), np.tile(np.arange(2, 12)[:, None], (1, 3)) + 0.5)
    samples = many_samples(flat, state, 32)
    assert set(np.asarray(samples.reward).tolist()) == set(range(2, 12))
    np.testing.assert_array_equal(np.asarray(samples.obs[:, 0]), np.asarray(samples.reward))


def test_flat_item_spec_validation_jit_vmap():
    spec = transition_spec(3, 2)
    item = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), spec)
    flat = make_flat_replay(10, 4, item=item)
    assert flat.init().data.obs.shape == (10, 3)
    with pytest.raises(ValueError, match="add of 11 items exceeds capacity=10"):
        flat.add(flat.init(), _items(0, 11))
    with pytest.raises(ValueError, match="give item or both obs_dim and act_dim"):
        make_flat_replay(10, 4, obs_dim=3)
    with pytest.raises(ValueError, match="give item or both obs_dim and act_dim"):
        make_flat_replay(10, 4, item=item, obs_dim=3, act_dim=2)
    with pytest.raises(ValueError, match="batch_size=11 must be <= capacity=10"):
        make_flat_replay(10, 11, item=item)
    # vmap over two buffers fed different data equals two solo buffers.
    batches = jax.tree.map(lambda a, b: jnp.stack([a, b]), _items(0, 6), _items(100, 6))
    init = jax.vmap(lambda _: flat.init())(jnp.arange(2))
    both = jax.jit(jax.vmap(flat.add))(jax.jit(jax.vmap(flat.add))(init, batches), batches)
    for i, start in enumerate((0, 100)):
        solo = flat.add(flat.add(flat.init(), _items(start, 6)), _items(start, 6))
        jax.tree.map(np.testing.assert_array_equal, jax.tree.map(lambda x, i=i: x[i], both), solo)
