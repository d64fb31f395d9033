"""SparseTabularPOMDP against the dense TabularPOMDP and against numpy ground truth."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pomdpjax.beliefs import Histogram
from pomdpjax.models.sparse import (SparseTabularPOMDP, sparse_from_triples, sparse_tabular_pomdp,
                                    to_sparse)
from pomdpjax.models.tabular import tabular_pomdp
from pomdpjax.policies import fixed_sequence_policy
from pomdpjax.simulate import run_episode


def random_dense(seed: int, A: int, S: int, Ob: int, density: float = 0.4):
    rng = np.random.default_rng(seed)
    T = rng.random((A, S, S)) * (rng.random((A, S, S)) < density)
    T[:, np.arange(S), rng.integers(0, S, S)] += 0.05          # every row non-empty
    T /= T.sum(-1, keepdims=True)
    O = rng.random((A, S, Ob))
    O /= O.sum(-1, keepdims=True)
    R = rng.normal(size=(A, S, S))
    b0 = rng.random(S)
    b0 /= b0.sum()
    return tabular_pomdp(T, O, R, b0, 0.9)


@pytest.fixture(scope="module")
def tiger_pair():
    T = np.array([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    O = np.array([[[0.85, 0.15], [0.15, 0.85]], np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    R = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]])
    dense = tabular_pomdp(T, O, R, [0.5, 0.5], 0.95)
    return dense, to_sparse(dense)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), A=st.sampled_from([1, 3]), S=st.sampled_from([2, 5, 8]),
       Ob=st.sampled_from([1, 3]))
def test_linear_algebra_matches_numpy(seed, A, S, Ob):
    dense = random_dense(seed, A, S, Ob)
    sp = to_sparse(dense)
    T = np.asarray(dense.T, np.float64)
    R = np.asarray(dense.R, np.float64)
    rng = np.random.default_rng(seed + 1)
    probs = rng.random(S)
    probs /= probs.sum()
    values = rng.normal(size=(4, S))
    many = rng.normal(size=(2, 40, S))         # >= 64 leading rows: the row-gather path
    np.testing.assert_allclose(sp.expected_reward(), (T * R).sum(-1), rtol=1e-5, atol=1e-5)
    for a in range(A):
        np.testing.assert_allclose(sp.predict(jnp.asarray(probs, jnp.float32), a), probs @ T[a],
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sp.expect_next(jnp.asarray(values, jnp.float32), a), values @ T[a].T,
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(sp.expect_next(jnp.asarray(many, jnp.float32), a), many @ T[a].T,
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(sp.expect_next(jnp.asarray(values[0], jnp.float32), a),
                                   values[0] @ T[a].T, rtol=1e-5, atol=1e-5)
    assert sp.num_states == S and sp.num_actions == A and sp.num_obs == Ob
    assert sp.num_successors == int((T > 0).sum(-1).max())
    np.testing.assert_array_equal(np.asarray(sp.to_dense().T), np.asarray(dense.T))


@pytest.mark.parametrize("S, density", [(24, 1.0), (24, 0.08), (6, 0.0)])
def test_expect_next_every_successor_count(S, density):
    """Successor lists of 1 (a permutation), a few (the sum written out term by
    term) and more than 16 (the gathered-rows sum), with few and many rows, and
    with each row's own action under ``vmap`` (as PBVI's backups call it)."""
    rng = np.random.default_rng(S)
    T = rng.random((2, S, S)) * (rng.random((2, S, S)) < density)
    T[:, np.arange(S), rng.permutation(S)] += 0.05 if density else 1.0
    T /= T.sum(-1, keepdims=True)
    dense = tabular_pomdp(T, np.full((2, S, 2), 0.5), rng.normal(size=(2, S)),
                          np.full(S, 1.0 / S), 0.9)
    sp = to_sparse(dense)
    assert (sp.num_successors > 16) == (density == 1.0)
    for rows in (3, 80):
        v = rng.normal(size=(rows, S))
        for a in range(2):
            np.testing.assert_allclose(sp.expect_next(jnp.asarray(v, jnp.float32), a),
                                       v @ T[a].T, rtol=1e-5, atol=1e-5)
    v = rng.normal(size=(5, S))
    acts = np.array([0, 1, 1, 0, 1])
    got = jax.jit(jax.vmap(lambda f, a: sp.expect_next(f, a)))(jnp.asarray(v, jnp.float32),
                                                                jnp.asarray(acts))
    np.testing.assert_allclose(got, np.einsum("ms,mts->mt", v, T[acts]), rtol=1e-5, atol=1e-5)


def test_predict_and_expect_next_under_jit_and_vmap(tiger_pair):
    dense, sp = tiger_pair
    probs = jnp.array([[0.3, 0.7], [0.9, 0.1]], jnp.float32)
    acts = jnp.arange(3, dtype=jnp.int32)
    got = jax.jit(jax.vmap(jax.vmap(sp.predict, (None, 0)), (0, None)))(probs, acts)   # [2, 3, S]
    want = jnp.einsum("bs,ast->bat", probs, dense.T)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    got = jax.jit(jax.vmap(sp.expect_next, (None, 0)))(probs, acts)                     # [3, 2, S]
    want = jnp.einsum("ast,bt->abs", dense.T, probs)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # the model itself is a pytree: vmap over a batch of models
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), sp)
    out = jax.vmap(lambda m: m.predict(probs[0], jnp.int32(1)))(batch)
    np.testing.assert_allclose(out, np.tile([0.5, 0.5], (2, 1)), rtol=1e-6)


def test_histogram_update_same_as_dense(tiger_pair):
    dense, sp = tiger_pair
    hd, hs = Histogram.from_model(dense), Histogram.from_model(sp)
    for a, o in [(0, 0), (0, 0), (0, 1), (1, 1), (0, 0)]:
        hd = hd.update(None, dense, jnp.int32(a), jnp.int32(o))
        hs = hs.update(None, sp, jnp.int32(a), jnp.int32(o))
        np.testing.assert_allclose(hs.probs, hd.probs, rtol=1e-6)
        np.testing.assert_allclose(hs.log_evidence, hd.log_evidence, rtol=1e-6)
    # hand Bayes: two growls on the left from uniform -> 0.85^2 / (0.85^2 + 0.15^2)
    h = Histogram.from_model(sp)
    for _ in range(2):
        h = h.update(None, sp, jnp.int32(0), jnp.int32(0))
    np.testing.assert_allclose(h.probs[0], 0.85**2 / (0.85**2 + 0.15**2), rtol=1e-6)


def test_transition_sampling_frequencies_and_log_probs():
    dense = random_dense(3, 2, 6, 2)
    sp = to_sparse(dense)
    keys = jax.random.split(jax.random.key(0), 40_000)
    for a, s in [(0, 0), (1, 4)]:
        draws = np.asarray(jax.vmap(lambda k: sp.transition(k, jnp.int32(s), jnp.int32(a)))(keys))
        freq = np.bincount(draws, minlength=6) / draws.size
        row = np.asarray(dense.T[a, s], np.float64)
        assert np.all(freq[row == 0] == 0), "sampled a successor of probability 0"
        np.testing.assert_allclose(freq, row, atol=4 * np.sqrt(0.25 / draws.size))
        lp = np.asarray(jax.vmap(lambda t: sp.transition_log_prob(t, jnp.int32(s), jnp.int32(a)))(
            jnp.arange(6)))
        np.testing.assert_allclose(np.exp(lp), row, rtol=1e-6, atol=0)
    assert float(sp.reward(jnp.int32(2), jnp.int32(1), jnp.int32(0))) == pytest.approx(
        float(dense.expected_reward()[1, 2]), rel=1e-6)


def test_duplicate_successors_add_up():
    # row (0, 0) lists successor 1 twice: 0.25 + 0.25
    ns = np.array([[[1, 1, 0], [1, 1, 1]]])
    P = np.array([[[0.25, 0.25, 0.5], [1.0, 0.0, 0.0]]])
    m = sparse_tabular_pomdp(ns, P, np.ones((1, 2, 1)), np.zeros((1, 2)), [1.0, 0.0], 0.9)
    np.testing.assert_allclose(m.predict(jnp.array([1.0, 0.0]), 0), [0.5, 0.5])
    np.testing.assert_allclose(np.exp(m.transition_log_prob(1, 0, 0)), 0.5, rtol=1e-6)
    np.testing.assert_allclose(m.to_dense().T[0], [[0.5, 0.5], [0.0, 1.0]])
    # padding (probability 0) is redirected to the row's own state
    assert np.asarray(m.next_states)[0, 1].tolist() == [1, 1, 1]


def test_sparse_from_triples_merges_and_packs():
    a = [0, 0, 0, 1, 0]
    s = [0, 0, 1, 1, 0]
    t = [2, 2, 0, 1, 1]
    p = [0.25, 0.25, 1.0, 1.0, 0.5]
    ns, P = sparse_from_triples(2, 3, a, s, t, p)
    assert ns.shape == (2, 3, 2)
    assert ns[0, 0].tolist() == [1, 2] and P[0, 0].tolist() == [0.5, 0.5]
    assert ns[0, 1].tolist() == [0, 1] and P[0, 1].tolist() == [1.0, 0.0]
    assert P[0, 2].sum() == 0 and ns[0, 2].tolist() == [2, 2]
    with pytest.raises(ValueError, match=r"K=1 is too small: row \(a=0, s=0\) has 2"):
        sparse_from_triples(2, 3, a, s, t, p, K=1)
    with pytest.raises(ValueError, match=r"s_next\[1\] = 7 is out of range"):
        sparse_from_triples(2, 3, [0, 0], [0, 0], [0, 7], [1, 1])


def test_validation_names_the_offending_entry():
    ok = dict(next_states=np.zeros((1, 2, 1), int), next_probs=np.ones((1, 2, 1)),
              O=np.ones((1, 2, 1)), R=np.zeros((1, 2)), b0=[0.5, 0.5], discount=0.9)
    sparse_tabular_pomdp(**ok)
    with pytest.raises(ValueError, match=r"next_states\[a=0, s=1, k=0\] = 2 is out of range"):
        sparse_tabular_pomdp(**{**ok, "next_states": np.array([[[0], [2]]])})
    with pytest.raises(ValueError, match=r"next_probs\[a=0, s=1\] sums to 0\.5"):
        sparse_tabular_pomdp(**{**ok, "next_probs": np.array([[[1.0], [0.5]]])})
    m = sparse_tabular_pomdp(**{**ok, "next_probs": np.array([[[1.0], [0.5]]])}, renormalize=True)
    assert float(m.next_probs[0, 1, 0]) == 1.0
    with pytest.raises(ValueError, match=r"next_probs\[a=0, s=0, k=0\] = -1 is negative"):
        sparse_tabular_pomdp(**{**ok, "next_probs": np.array([[[-1.0], [1.0]]])}, renormalize=True)
    with pytest.raises(ValueError, match=r"R must have shape \[A=1, S=2\]"):
        sparse_tabular_pomdp(**{**ok, "R": np.zeros((1, 2, 2))})
    with pytest.raises(ValueError, match=r"R\[a=0, s=1\] is nan"):
        sparse_tabular_pomdp(**{**ok, "R": np.array([[0.0, np.nan]])})
    with pytest.raises(ValueError, match="discount must be in"):
        sparse_tabular_pomdp(**{**ok, "discount": 1.5})
    with pytest.raises(ValueError, match=r"K=1 is too small: T\[a=0, s=0\] has 2"):
        to_sparse(tabular_pomdp(np.full((1, 2, 2), 0.5), np.ones((1, 2, 1)), np.zeros((1, 2)),
                                [1, 0], 0.9), K=1)


def test_wider_K_pads_without_changing_the_model(tiger_pair):
    dense, _ = tiger_pair
    wide = to_sparse(dense, K=4)
    assert wide.num_successors == 4
    np.testing.assert_array_equal(np.asarray(wide.to_dense().T), np.asarray(dense.T))


def test_episode_runner_on_sparse_model(tiger_pair):
    dense, sp = tiger_pair
    assert isinstance(sp, SparseTabularPOMDP)
    planner = fixed_sequence_policy([0, 0, 1])
    ep_s = run_episode(jax.random.key(1), sp, sp, Histogram.from_model(sp), planner, 6)
    # listen, listen, open-left, repeated: rewards -1, -1 then -100 or 10
    r = np.asarray(ep_s.rewards)
    assert r[0] == -1 and r[1] == -1 and r[3] == -1 and r[4] == -1
    assert r[2] in (-100.0, 10.0) and r[5] in (-100.0, 10.0)
    assert np.asarray(ep_s.actions).tolist() == [0, 0, 1, 0, 0, 1]


# ----- tabulate_sparse: successor lists straight from a generative model -------------------------
@pytest.mark.parametrize("name", ["rocksample-4-2", "rocksample-5-3"])
def test_tabulate_sparse_equals_the_dense_export(name):
    import pomdpjax as pj

    m = pj.make(name)
    got, want = m.as_sparse_tabular(), to_sparse(m.as_tabular())
    for field in ("next_states", "next_probs", "O", "R", "b0", "terminal"):
        np.testing.assert_array_equal(np.asarray(getattr(got, field)),
                                      np.asarray(getattr(want, field)), err_msg=field)
    # each listed successor is the one transition_log_prob gives probability one
    states = m.enumerate_states()
    s = jax.tree_util.tree_map(lambda x: x[::7], states)

    @jax.jit            # one program for every action (eager calls compile op by op)
    def support(s, a):
        nxt, p = jax.vmap(lambda st: m.transition_support(st, a))(s)
        lp = jax.vmap(lambda n, st: m.transition_log_prob(
            jax.tree_util.tree_map(lambda x: x[0], n), st, a))(nxt, s)
        return lp, p

    for a in range(m.num_actions):
        lp, p = support(s, jnp.int32(a))
        np.testing.assert_array_equal(np.asarray(lp), 0.0)
        np.testing.assert_array_equal(np.asarray(p), 1.0)


def test_large_rocksample_solves_sparse_and_agrees_with_the_pomdpx_file():
    """rocksample-7-8 (12,545 states) is past as_tabular's limit: the offline
    solvers get its successor lists, and its QMDP bound at b0 equals the one of
    SARSOP's RockSample_7_8.pomdpx (whose -100 moves end the episode where ours
    keep the rover in place: never an optimal action, so the MDP values agree)."""
    import pomdpjax as pj
    from pomdpjax.solvers import solver_spec
    from pomdpjax.solvers.alpha import linear_model

    m = pj.make("rocksample-7-8")
    with pytest.raises(ValueError, match="at most 2048"):
        m.as_tabular()
    lin = linear_model(m)
    assert isinstance(lin, SparseTabularPOMDP) and lin.num_states == 12545
    qmdp = solver_spec("qmdp")
    ours = qmdp.solve(m, qmdp.config({}))
    path = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp" / "RockSample_7_8.pomdpx"
    if not path.exists():
        pytest.skip(f"shared data not found: {path}")
    from pomdpjax.models.io import load_model

    theirs = qmdp.solve(load_model(path), qmdp.config({}))
    assert ours.upper == pytest.approx(theirs.upper, abs=1e-3)
    assert 27.0 < ours.upper < 28.0


def test_tabulate_sparse_errors():
    from pomdpjax.models.sparse import tabulate_sparse
    import pomdpjax as pj

    m = pj.make("rocksample-4-2")
    names = ("enumerate_states", "state_index", "transition_support", "obs_log_prob",
             "init_log_prob", "reward", "is_terminal")
    like = lambda drop, **extra: type("Partial", (), {  # noqa: E731
        **{k: getattr(m, k) for k in names if k != drop}, **extra})()
    with pytest.raises(AttributeError, match=r"needs model.transition_support\(\)"):
        tabulate_sparse(like("transition_support", num_obs=3))
    with pytest.raises(ValueError, match="num_obs"):
        tabulate_sparse(like(None))
