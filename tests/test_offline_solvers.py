"""Offline solvers: exact / pruned value iteration, QMDP, FIB, PBVI, alpha policies.

Truth comes from outside the code under test: hand-computed Tiger values, a
brute-force belief-tree recursion, SARSOP's reference bounds (REFERENCE.md).
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import pomdpjax
from pomdpjax.solvers import make_solver
from pomdpjax.solvers.alpha import AlphaVectorPolicy, belief_probs, linear_model, masked_reward
from pomdpjax.solvers.pbvi import (blind_lower_bound, bounds, buffers, expansion, kernels, pbvi,
                                   point_backup, structure, sweep)
from pomdpjax.solvers.qmdp import fast_informed_bound, qmdp
from pomdpjax.solvers.vi import (exact_value_iteration, projections, prune,
                                 pruned_value_iteration, sup_norm_difference)

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"
# SARSOP lower bounds after 60 s (REFERENCE.md); Tiger converged.
SARSOP_LOWER = {"Tiger.pomdp": 19.3711, "Tiger.pomdpx": 19.3711, "Hallway.pomdp": 0.9937,
                "Hallway2.pomdp": 0.3590, "TagAvoid.pomdp": -6.2007,
                "RockSample_7_8.pomdpx": 21.1127}


def _point_backup(model, beliefs, alphas, actions, *args, **kw):
    """``kernels.point_backup`` as one compiled program (a fresh ``jit`` per call,
    so settings monkeypatched before the call apply): called eagerly, it would
    dispatch and compile op by op."""
    return jax.jit(lambda b, al, ac: kernels.point_backup(model, b, al, ac, *args, **kw))(
        beliefs, alphas, actions)


@pytest.fixture(scope="module")
def tiger():
    return pomdpjax.make("tiger").as_tabular()


def _arrays(m):
    return (np.asarray(m.T, np.float64), np.asarray(m.O, np.float64),
            np.asarray(m.expected_reward(), np.float64), float(m.discount))


def brute_force_value(m, b, h):
    """V_h(b) by the belief-tree recursion over all action/observation sequences."""
    T, O, R, g = _arrays(m)
    if h == 0:
        return 0.0
    best = -np.inf
    for a in range(T.shape[0]):
        v = float(R[a] @ b)
        pred = b @ T[a]
        for o in range(O.shape[2]):
            po = pred * O[a, :, o]
            p = po.sum()
            if p > 1e-12:
                v += g * p * brute_force_value(m, po / p, h - 1)
        best = max(best, v)
    return best


# ----- exact value iteration ------------------------------------------------------
def test_vi_hand_values_tiger(tiger):
    b0 = np.array([0.5, 0.5])
    # horizon 1: listen (-1) beats opening (0.5 * -100 + 0.5 * 10 = -45)
    assert exact_value_iteration(tiger, 1).value == pytest.approx(-1.0, abs=1e-5)
    # horizon 2 at b0: listen twice = -1 - 0.95 = -1.95 (listen then open: -1 + 0.95 * -6.5)
    assert exact_value_iteration(tiger, 2).value == pytest.approx(-1.95, abs=1e-5)
    # horizon 1 at a confident belief: open-right pays 0.97 * 10 - 0.03 * 100 = 6.7
    p1 = exact_value_iteration(tiger, 1).policy
    assert float(p1.value(jnp.array([0.97, 0.03]))) == pytest.approx(6.7, abs=1e-4)
    assert int(p1.action(jnp.array([0.97, 0.03]))) == 2
    # horizon 2 at (0.85, 0.15): listen then open right after growl-left.
    # P(growl-left) = 0.85 * 0.85 + 0.15 * 0.15 = 0.745, posterior 0.7225 / 0.745
    pl = 0.7225 / 0.745
    open_r = pl * 10 - (1 - pl) * 100
    v2 = -1 + 0.95 * (0.745 * max(open_r, -1) + 0.255 * -1)
    p2 = exact_value_iteration(tiger, 2).policy
    assert float(p2.value(jnp.array([0.85, 0.15]))) == pytest.approx(max(v2, -6.5 - 0.95), abs=1e-4)
    assert brute_force_value(tiger, b0, 2) == pytest.approx(-1.95, abs=1e-6)


def test_vi_enumeration_and_pruning_agree_with_brute_force(tiger):
    rng = np.random.default_rng(0)
    beliefs = np.concatenate([np.eye(2), rng.dirichlet([1, 1], size=8)])
    for h in (1, 2, 3):
        full = exact_value_iteration(tiger, h).policy
        pr = pruned_value_iteration(tiger, horizon=h).policy
        assert pr.num_vectors <= full.num_vectors
        for b in beliefs:
            truth = brute_force_value(tiger, b, h)
            assert float(full.value(jnp.asarray(b, jnp.float32))) == pytest.approx(truth, abs=1e-3)
            assert float(pr.value(jnp.asarray(b, jnp.float32))) == pytest.approx(truth, abs=1e-3)


def test_vi_refuses_explosion_and_bad_horizon(tiger):
    with pytest.raises(ValueError, match="max_vectors"):
        exact_value_iteration(tiger, 4, max_vectors=1000)
    for bad in (0, -1, 1.5, "3"):
        with pytest.raises(ValueError, match="horizon must be a positive integer"):
            exact_value_iteration(tiger, bad)
        with pytest.raises(ValueError, match="horizon must be a positive integer"):
            pruned_value_iteration(tiger, horizon=bad)
    with pytest.raises(ValueError, match="time_limit must be a positive"):
        pruned_value_iteration(tiger, time_limit=0)


def test_prune_keeps_exactly_the_useful_vectors():
    # S = 2: a (1,0), b (0,1), c (0.6,0.6) useful in the middle, d (0.4,0.4) dominated
    # by the envelope but by no single vector, e pointwise dominated by a.
    al = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.6], [0.4, 0.4], [0.9, -0.1]])
    kept, acts = prune(al, np.arange(5))
    assert sorted(acts.tolist()) == [0, 1, 2]
    # the sup-norm difference of two PWLC functions, by hand: removing c changes V
    # most at b = (0.5, 0.5): 0.6 - 0.5
    assert sup_norm_difference(al[:3], al[:2]) == pytest.approx(0.1, abs=1e-7)


@pytest.mark.slow
def test_tiger_converges_to_sarsop_value(tiger):
    # bounded by iterations, not seconds; the warm start is the last sweep's few
    # vectors (the archive's thousand near-duplicates make the pruning's LPs
    # slow, and how many there are depends on the sawtooth's seconds)
    warm = pbvi(tiger, 1e6, tol=1e-3, max_sweeps=40, policy_vectors="final")
    res = pruned_value_iteration(tiger, tol=0.01, init=warm.policy, max_iter=40)
    assert res.info["converged"]
    assert res.lower <= 19.3711 + 1e-3 and res.upper >= 19.3711 - 1e-3
    assert res.upper - res.lower <= 0.01
    assert res.value == pytest.approx(19.37, abs=0.01)


# ----- QMDP and FIB ------------------------------------------------------------------
def test_qmdp_tiger_closed_form(tiger):
    # Knowing the state, always open the free door: V_MDP = 10 / (1 - 0.95) = 200, so
    # Q(listen) = -1 + 0.95 * 200 = 189 beats Q(open) = 0.5 * (-90) + 0.5 * 200 = 55 at b0.
    r = qmdp(tiger)
    assert r.upper == pytest.approx(189.0, abs=1e-3)
    q = np.asarray(r.policy.alphas)
    np.testing.assert_allclose(q[0], [189.0, 189.0], atol=1e-3)
    np.testing.assert_allclose(q[1], [-100 + 190.0, 10 + 190.0], atol=1e-3)


def test_fib_below_qmdp_above_optimum_tiger(tiger):
    q = np.asarray(qmdp(tiger).policy.alphas)
    f = fast_informed_bound(tiger)
    assert np.all(np.asarray(f.policy.alphas) <= q + 1e-4)
    assert f.upper >= 19.3721 - 1e-4   # SARSOP's upper bound on Tiger


def _files():
    if not DATA.is_dir():
        return []
    return [f for f in SARSOP_LOWER if (DATA / f).exists()]


@pytest.fixture(scope="module")
def file_models():
    if not DATA.is_dir():
        pytest.skip(f"shared data folder {DATA} is absent")
    io = pytest.importorskip("pomdpjax.models.io")
    return {f: io.load_model(DATA / f) for f in _files()}


def test_qmdp_fib_bound_sarsop_lower_on_every_file(file_models):
    assert file_models, "no reference files found"
    for name, m in file_models.items():
        q = qmdp(m)
        f = fast_informed_bound(m)
        assert np.all(np.asarray(f.policy.alphas) <= np.asarray(q.policy.alphas) + 1e-3), name
        assert f.upper <= q.upper + 1e-4, name
        assert f.upper >= SARSOP_LOWER[name], (name, f.upper)
        assert q.upper >= SARSOP_LOWER[name], (name, q.upper)


def test_fib_grouped_by_observation_matches_the_dense_backup():
    """A sparse model whose states emit few of many observations takes the grouped
    FIB backup (successor-observation pairs grouped by observation); it equals the
    dense backup on random Q, with padding successors, a terminal state and
    successors that share an observation, and so does the whole bound."""
    from pomdpjax.models.sparse import to_sparse
    from pomdpjax.solvers.qmdp import fib_backup, fib_backup_grouped, fib_observation_groups

    rng = np.random.default_rng(11)
    S, A, nO = 24, 3, 20
    T = np.zeros((A, S, S))
    for a in range(A):
        for s in range(S):
            nxt = rng.choice(S, rng.integers(1, 4), replace=False)    # 1-3 successors
            T[a, s, nxt] = rng.dirichlet(np.ones(nxt.size))
    O = np.zeros((A, S, nO))
    for a in range(A):
        for s in range(S):
            obs = rng.choice(4, rng.integers(1, 3), replace=False) + 4 * (s % 5)
            O[a, s, obs] = rng.dirichlet(np.ones(obs.size))
    m = pomdpjax.tabular_pomdp(T, O, rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9,
                               terminal=np.arange(S) == S - 1)
    sp = to_sparse(m)
    groups = fib_observation_groups(sp)
    assert groups is not None and fib_observation_groups(m) is None
    for _ in range(3):
        q = jnp.asarray(rng.normal(size=(A, S)), jnp.float32)
        np.testing.assert_allclose(fib_backup_grouped(sp, q, groups), fib_backup(m, q),
                                   rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fast_informed_bound(sp).policy.alphas,
                               fast_informed_bound(m).policy.alphas, atol=1e-4)
    # every state emitting most observations: the dense backup
    assert fib_observation_groups(to_sparse(pomdpjax.tabular_pomdp(
        T, np.full((A, S, nO), 1.0 / nO), rng.normal(size=(A, S)), np.full(S, 1.0 / S),
        0.9))) is None


def test_sparse_and_dense_agree(tiger):
    sparse = pytest.importorskip("pomdpjax.models.sparse")
    sp = sparse.to_sparse(tiger)
    np.testing.assert_allclose(qmdp(sp).policy.alphas, qmdp(tiger).policy.alphas, atol=1e-4)
    np.testing.assert_allclose(fast_informed_bound(sp).policy.alphas,
                               fast_informed_bound(tiger).policy.alphas, atol=1e-4)
    al = jnp.asarray([[1.0, -2.0], [0.5, 3.0], [-1.0, 0.0]])
    np.testing.assert_allclose(projections(sp, al), projections(tiger, al), atol=1e-5)
    B = jnp.asarray([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]])
    acts = jnp.arange(3, dtype=jnp.int32)
    for x, y in zip(point_backup(sp, B, al, acts), point_backup(tiger, B, al, acts)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-4)


def test_point_backup_matches_exact_backup_at_beliefs(tiger):
    """A point-based backup at b equals the exact backup's value at b."""
    al = exact_value_iteration(tiger, 2).policy
    exact3 = exact_value_iteration(tiger, 3).policy
    B = jnp.asarray(np.random.default_rng(1).dirichlet([1, 1], size=16), jnp.float32)
    _, _, val, _, _ = point_backup(tiger, B, al.alphas, al.actions)
    np.testing.assert_allclose(np.asarray(val), np.asarray(exact3.value(B)), atol=1e-3)


# ----- PBVI ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiger_pbvi(tiger):
    return pbvi(tiger, 60.0, tol=1e-3, seed=0)


def test_pbvi_tiger_bounds_and_monotone(tiger_pbvi, tiger):
    r = tiger_pbvi
    hist = np.asarray(r.history)
    assert np.all(np.diff(hist[:, 1]) >= -1e-4), "lower bound decreased"
    assert np.all(hist[:, 1] <= hist[:, 2] + 1e-6)
    assert r.lower <= r.upper
    blind = float(blind_lower_bound(tiger).value(tiger.b0))
    assert r.lower >= blind - 1e-6
    # the optimum is 19.3711 (SARSOP's converged bounds); a valid lower bound
    # cannot exceed its upper bound 19.3721 beyond float32 round-off
    assert 19.36 <= r.lower <= 19.3721 + 1e-3
    # the sawtooth upper bound meets it: the run stops on the gap (tol = 1e-3),
    # and the upper bound never rises
    assert r.info["upper_kind"] == "sawtooth"
    assert r.upper - r.lower <= 1e-3 + 1e-6
    assert 19.3711 - 1e-3 <= r.upper <= 19.3721 + 1e-3
    assert np.all(np.diff(hist[:, 2]) <= 1e-6), "upper bound increased"


def test_pbvi_records_a_bound_raised_by_a_trajectory_backup(tiger):
    """On Tiger every trajectory backup raises the bound at b0 before its sweep
    could: the history holds a point after each (one more per sweep), and a run
    whose target such a point meets stops there, before that sweep. The pass
    backs up b0 itself last, against the set the sweep's backup of b0 then
    uses, so the sweeps add nothing there. The lower bound is the returned
    policy's value at b0, with the default archive and with the last set
    alone, and never above V*."""
    full = pbvi(tiger, 30.0, seed=0, max_sweeps=4)
    hist = np.asarray(full.history)
    assert len(hist) == 2 * full.iterations + 1
    rises = np.diff(hist[:, 1])
    assert np.all(rises[0::2] > 0)                # the trajectory backups
    np.testing.assert_allclose(rises[1::2], 0.0, atol=1e-5)   # the sweeps after them
    target = float(hist[3, 1])          # the second expansion's trajectory backup
    for kind in ("all", "final"):
        r = pbvi(tiger, 30.0, seed=0, target_lower=target, policy_vectors=kind)
        assert r.iterations == 1 and len(r.history) == 4
        assert r.lower == pytest.approx(target, abs=1e-6)
        assert r.info["time_to_target"] == r.history[-1][0]
        assert r.value == pytest.approx(r.lower, abs=1e-5)
        assert r.lower <= 19.3721 + 1e-3


@pytest.mark.slow
def test_pbvi_simulated_return_agrees_with_bound(tiger_pbvi, tiger):
    planner = tiger_pbvi.policy.as_planner()
    res = pomdpjax.evaluate(jax.random.key(3), tiger, tiger, pomdpjax.Histogram.from_model(tiger),
                            planner, num_episodes=1000, max_steps=200)
    mean, se = res.summary["mean_discounted_return"], res.summary["stderr"]
    assert abs(mean - tiger_pbvi.lower) <= 3 * se, (mean, se, tiger_pbvi.lower)


def test_pbvi_bad_input(tiger):
    for bad in (0, -1.0, float("nan"), None, "x"):
        with pytest.raises(ValueError, match="time_limit must be a positive"):
            pbvi(tiger, bad)
    with pytest.raises(ValueError, match="max_beliefs"):
        pbvi(tiger, 1.0, max_beliefs=0)
    with pytest.raises(ValueError, match="discount"):
        pbvi(pomdpjax.tabular_pomdp(np.ones((1, 1, 1)), np.ones((1, 1, 1)), np.zeros((1, 1)),
                                    np.ones(1), 1.0), 1.0)


@pytest.mark.slow
def test_pbvi_hallway_short_run(file_models):
    m = file_models.get("Hallway.pomdp")
    if m is None:
        pytest.skip("Hallway.pomdp absent")
    r = pbvi(m, 1e6, seed=0, max_sweeps=4)        # bounded by sweeps, not seconds
    hist = np.asarray(r.history)
    assert np.all(np.diff(hist[:, 1]) >= -1e-5)
    assert r.lower <= r.upper
    assert r.upper >= SARSOP_LOWER["Hallway.pomdp"]
    assert r.lower > float(blind_lower_bound(m).value(m.b0))


def test_solve_clock_counts_compilation_apart():
    """A function compiled inside the clock's run is counted in ``compile_s``;
    calling it again compiles nothing; ``elapsed`` is the wall time less it,
    and a closed clock keeps its reading."""
    from pomdpjax.solvers.alpha import SolveClock

    x = jnp.ones(13)
    with SolveClock() as clock:
        f = jax.jit(lambda v: jnp.cumsum(v) * 3.0 + 1.0)     # a new function: compiles
        f(x).block_until_ready()
        c1 = clock.compile_s()
        assert c1 > 0.0
        f(x).block_until_ready()
        assert clock.compile_s() == c1
        assert 0.0 <= clock.elapsed() <= clock.wall() - c1 + 1e-6
    assert clock.compile_s() == c1


def test_pbvi_tiny_time_limit_stops_after_the_first_iteration(tiger):
    """The time limit counts solving, not compiling, and is read after each
    phase; the first iteration always runs whole. With a limit far below one
    iteration the run returns after its first sweep with a valid bound, and
    reports its compilation within its wall time (as the other offline solvers
    do)."""
    r = pbvi(tiger, 1e-9, seed=0, upper_bound="fib")
    assert r.iterations == 1
    assert 0.0 <= r.info["compile_s"] <= r.wall_s
    blind = float(blind_lower_bound(tiger).value(tiger.b0))
    assert blind - 1e-6 <= r.lower <= r.upper
    assert r.history[-1][1] == r.lower
    for res in (qmdp(tiger), fast_informed_bound(tiger), pruned_value_iteration(tiger, horizon=2)):
        assert 0.0 <= res.info["compile_s"] <= res.wall_s


# ----- alpha-vector policy --------------------------------------------------------
def test_alpha_policy_value_action_by_hand():
    p = AlphaVectorPolicy.create([[1.0, 0.0], [0.0, 1.0], [0.6, 0.6]], [2, 0, 1])
    b = jnp.asarray([[1.0, 0.0], [0.5, 0.5], [0.1, 0.9]])
    np.testing.assert_allclose(np.asarray(p.value(b)), [1.0, 0.6, 0.9], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(p.action(b)), [2, 1, 0])
    assert float(jax.jit(p.value)(b[1])) == pytest.approx(0.6)


def test_alpha_policy_create_errors():
    with pytest.raises(ValueError, match=r"alphas\[0, 1\]"):
        AlphaVectorPolicy.create([[0.0, np.nan]], [0])
    with pytest.raises(ValueError, match=r"actions\[1\]=5 is out of range"):
        AlphaVectorPolicy.create([[0.0], [1.0]], [0, 5], num_actions=3)
    with pytest.raises(ValueError, match="shape"):
        AlphaVectorPolicy.create([[0.0], [1.0]], [0])


def test_policy_save_load_round_trip(tmp_path, tiger):
    p = exact_value_iteration(tiger, 3).policy
    p.save(tmp_path / "pol.npz")
    q = AlphaVectorPolicy.load(tmp_path / "pol.npz", num_actions=3)
    np.testing.assert_array_equal(np.asarray(p.alphas), np.asarray(q.alphas))
    np.testing.assert_array_equal(np.asarray(p.actions), np.asarray(q.actions))
    io = pytest.importorskip("pomdpjax.models.io")
    if not hasattr(io, "write_policy"):
        pytest.skip("no SARSOP .policy writer")
    p.save(tmp_path / "pol.policy")
    r = AlphaVectorPolicy.load(tmp_path / "pol.policy")
    np.testing.assert_array_equal(np.asarray(p.alphas), np.asarray(r.alphas))
    np.testing.assert_array_equal(np.asarray(p.actions), np.asarray(r.actions))
    with pytest.raises(FileNotFoundError, match="policy file not found"):
        AlphaVectorPolicy.load(tmp_path / "missing.npz")


@settings(max_examples=10, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=1, max_size=20))
def test_belief_probs_of_particles_is_empirical_histogram(states):
    class P:  # a particle set over integer states
        pass

    bel = P()
    bel.states = jnp.asarray(states, jnp.int32)
    probs = np.asarray(belief_probs(bel, 5))
    np.testing.assert_allclose(probs, np.bincount(states, minlength=5) / len(states), atol=1e-6)


def test_registry_and_linear_model(tiger):
    composed = pomdpjax.make("tiger")
    assert linear_model(composed).num_states == 2
    planner = make_solver("qmdp", composed, {"time_limit": None})
    a, _, info = planner.plan(jax.random.key(0), tiger, pomdpjax.Histogram.from_model(tiger), ())
    assert int(a) == 0 and float(info["value"]) == pytest.approx(189.0, abs=1e-3)
    with pytest.raises(ValueError, match="unknown solver"):
        make_solver("not-a-solver", tiger, {})
    with pytest.raises(TypeError, match="tabular model"):
        linear_model(object())


def _ring_transitions(rng: np.random.Generator, S: int, A: int) -> np.ndarray:
    """float64[A, S, S]: under action ``a`` each state moves to itself or to the
    state ``1 + a`` ahead (mod ``S``), with random probabilities (two
    successors per state: the sparse paths' test models)."""
    T = np.zeros((A, S, S))
    for a in range(A):
        for s in range(S):
            T[a, s, [s, (s + 1 + a) % S]] = rng.dirichlet([1, 1])
    return T


def _ring_problem(rng: np.random.Generator, S: int = 40, A: int = 3, nO: int = 4):
    """A ring model (:func:`_ring_transitions`), six beliefs with three states
    each, and nine random vectors with their actions: the support tests' case."""
    T = _ring_transitions(rng, S, A)
    m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                               rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    B = np.zeros((6, S), np.float32)
    for i in range(6):
        B[i, rng.choice(S, 3, replace=False)] = rng.dirichlet([1, 1, 1])
    al = jnp.asarray(rng.normal(size=(9, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 9), jnp.int32)
    return m, jnp.asarray(B), al, ac


def test_support_restricted_backup_is_exact():
    """Scoring on the predicted belief's support gives the dense backup exactly."""

    m, B, al, ac = _ring_problem(np.random.default_rng(2))
    S = m.num_states
    k = int(expansion.max_pred_support(m, B))
    assert k <= 6
    sup = expansion.support_bucket(k, S)
    assert sup == 16
    dense = _point_backup(m, B, al, ac)
    sparse = _point_backup(m, B, al, ac, sup)
    for x, y in zip(dense, sparse):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    # the whole sweep and the trajectory backup, which hold the transposed set
    # and the beliefs' supports, agree with their dense versions too

    valid = jnp.asarray([True] * 5 + [False])
    key = jax.random.key(0)
    d = sweep.perseus_sweep(m, key, B, valid, al, ac, batch=2)
    s_ = sweep.perseus_sweep(m, key, B, valid, al, ac, batch=2, support=sup)
    assert int(d[2]) == int(s_[2]) > 0
    n = int(d[2])
    np.testing.assert_allclose(np.asarray(d[0][:n]), np.asarray(s_[0][:n]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(d[1][:n]), np.asarray(s_[1][:n]))
    tb, tok = B.reshape(3, 2, S), jnp.asarray([[True, True], [True, False], [False, False]])
    d = sweep.trajectory_backup(m, tb, tok, al, ac)
    s_ = sweep.trajectory_backup(m, tb, tok, al, ac, support=sup)
    np.testing.assert_allclose(np.asarray(d[0]), np.asarray(s_[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(d[1]), np.asarray(s_[1]))


def test_sweep_backs_up_its_always_rows_even_when_covered(tiger):
    """Tiger, one old vector alpha = (0, -100), b0 = (.5, .5) flagged wide (drawn
    last) and b1 = (.9, .1). By hand: b1's backup is listen, -1 + .95 (-10) =
    -10.5 < -10, so b1 keeps alpha, which covers b0 at its old value -50; b0's own
    backup is listen, -1 + .95 (-50) = -48.5. Plain Perseus never backs b0 up;
    with b0 among the ``always`` rows the new set is worth -48.5 there."""

    m = linear_model(tiger)
    B = jnp.asarray([[0.5, 0.5], [0.9, 0.1]], jnp.float32)
    al = jnp.asarray([[0.0, -100.0]], jnp.float32)
    ac = jnp.zeros((1,), jnp.int32)
    kw = dict(batch=1, support=2, wide=jnp.asarray([True, False]),
              wide_idx=jnp.asarray([0], jnp.int32), wide_batch=1)

    def values(always):
        a_, _, n, complete = sweep.perseus_sweep(m, jax.random.key(0), B, jnp.asarray([True, True]),
                                            al, ac, always=always, **kw)
        assert bool(complete)
        return np.max(np.asarray(B) @ np.asarray(a_[:int(n)]).T, axis=1)

    plain = values(None)
    np.testing.assert_allclose(plain, [-50.0, -10.0], atol=1e-4)
    forced = values(jnp.asarray([True, False]))
    np.testing.assert_allclose(forced, [-48.5, -10.0], atol=1e-4)


def test_sweep_that_fills_its_buffer_keeps_the_old_set(tiger):
    """The sweep's output holds at most ``min(M, max(2 N, 8 batch)) + batch``
    rows. Twelve Tiger beliefs, all flagged ``always`` (each backed up whatever
    covers it), one old vector and batches of one: nine rows, nine backups,
    three beliefs left, so the sweep reports itself incomplete and
    :func:`sweep.sweep_set` adds the old vector; with four flagged beliefs it
    completes and adds nothing. Either way no belief ends below its old value."""

    m = linear_model(tiger)
    p = np.linspace(0.02, 0.98, 12).astype(np.float32)
    B = np.stack([p, 1.0 - p], axis=1)
    al = np.asarray([[-20.0, -20.0]], np.float32)
    ac = np.zeros((1,), np.int32)
    old = np.max(B @ al.T, axis=1)
    for flagged, want_complete in ((12, False), (4, True)):
        always = jnp.asarray(np.arange(12) < flagged)
        buf_a, buf_u, n, complete = sweep.perseus_sweep(
            m, jax.random.key(0), jnp.asarray(B), jnp.ones(12, bool), jnp.asarray(al),
            jnp.asarray(ac), batch=1, always=always)
        assert bool(complete) is want_complete
        assert buf_a.shape == (9, 2)
        if not want_complete:
            assert int(n) == 9
        new_a, new_u = sweep.sweep_set(buf_a, buf_u, n, complete, al, ac)
        assert new_a.shape[0] == int(n) + (0 if want_complete else 1)
        assert new_u.shape == new_a.shape[:1]
        assert np.all(np.max(B @ new_a.T, axis=1) >= old - 1e-5)


def test_sweep_writes_into_donated_buffers_and_host_rows_outlive_them(tiger):
    """A sweep given last sweep's outputs as ``out`` builds the same set as one
    that allocates its own; the host copy of its rows survives the buffers'
    donation to the next sweep; a buffer of the wrong size is refused."""

    m = linear_model(tiger)
    p = np.linspace(0.02, 0.98, 12).astype(np.float32)
    B = jnp.asarray(np.stack([p, 1.0 - p], axis=1))
    al = np.asarray([[-20.0, -20.0]], np.float32)
    ac = np.zeros((1,), np.int32)
    args = (m, jax.random.key(3), B, jnp.ones(12, bool), jnp.asarray(al), jnp.asarray(ac))
    ref_a, ref_u, ref_n, _ = sweep.perseus_sweep(*args, batch=2)
    n_rows = sweep.sweep_rows(12, 1, 2, False)
    assert ref_a.shape == (n_rows, 2)
    stale = buffers.zero_rows(n_rows, 2)
    stale = (stale[0] + 7.0, stale[1])          # rows past the count hold anything
    buf_a, buf_u, n, complete = sweep.perseus_sweep(*args, batch=2, out=stale)
    assert int(n) == int(ref_n) > 0
    new_a, new_u = sweep.sweep_set(buf_a, buf_u, n, complete, al, ac)
    np.testing.assert_array_equal(new_a[:int(n)], np.asarray(ref_a)[:int(n)])
    np.testing.assert_array_equal(new_u[:int(n)], np.asarray(ref_u)[:int(n)])
    kept = new_a.copy()
    sweep.perseus_sweep(*args[:1], jax.random.key(4), *args[2:], batch=2, out=(buf_a, buf_u))
    assert buf_a.is_deleted()                   # donated, and written over
    np.testing.assert_array_equal(new_a, kept)
    with pytest.raises(ValueError, match="out must be"):
        sweep.perseus_sweep(*args, batch=2, out=buffers.zero_rows(n_rows + 1, 2))


def test_trajectory_backup_backs_up_the_root_last(tiger):
    """Tiger, the set {(-30, -30)}, one trajectory of one step, b1 = (.85, .15).
    By hand: b1's backup is listen, -1 + .95 (-30) = -29.5 in both states
    (opening the right door: .85 (10) + .15 (-100) + .95 (-30) = -35). With
    ``root`` b0 = (.5, .5), backed up after b1 against the set and b1's
    vector: listen, -1 + .95 (-29.5) = -29.025; without it, b0 is worth -29.5
    under the new vectors. The trajectory's own rows do not change."""

    m = linear_model(tiger)
    tb = jnp.asarray([[[0.85, 0.15]]], jnp.float32)
    tok = jnp.asarray([[True]])
    al = jnp.asarray([[-30.0, -30.0]], jnp.float32)
    ac = jnp.zeros((1,), jnp.int32)
    b0 = jnp.asarray([0.5, 0.5], jnp.float32)
    plain_a, plain_u = sweep.trajectory_backup(m, tb, tok, al, ac)
    got_a, got_u = sweep.trajectory_backup(m, tb, tok, al, ac, root=b0)
    assert plain_a.shape == (1, 2) and got_a.shape == (2, 2)
    np.testing.assert_allclose(np.asarray(plain_a), [[-29.5, -29.5]], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got_a[:1]), np.asarray(plain_a))
    np.testing.assert_allclose(np.asarray(got_a[1]), [-29.025, -29.025], atol=1e-5)
    listen = int(np.asarray(plain_u)[0])
    assert int(np.asarray(got_u)[1]) == listen
    # the sparse path (tracked supports) gives the same root vector
    sp_a, _ = sweep.trajectory_backup(m, tb, tok, al, ac, support=2, root=b0,
                                 traj_support=jnp.asarray([[[0, 1]]], jnp.int32))
    np.testing.assert_allclose(np.asarray(sp_a), np.asarray(got_a), atol=1e-5)


def test_trajectory_backup_writes_every_row_of_donated_buffers(tiger):
    """Buffers passed as ``out`` (the last call's, donated) give the rows of
    fresh ones, a skipped step's (every trajectory ended) included, whatever
    they held; a buffer of the wrong size is refused."""

    m = linear_model(tiger)
    tb = jnp.asarray([[[0.85, 0.15], [0.5, 0.5]], [[0.97, 0.03], [0.5, 0.5]],
                      [[0.5, 0.5], [0.5, 0.5]]], jnp.float32)
    tok = jnp.asarray([[True, True], [True, False], [False, False]])   # step 2 skipped
    al = jnp.asarray([[-30.0, -30.0], [-40.0, 5.0]], jnp.float32)
    ac = jnp.asarray([1, 2], jnp.int32)
    b0 = jnp.asarray([0.5, 0.5], jnp.float32)
    for kw in ({}, {"support": 2}):
        ref_a, ref_u = sweep.trajectory_backup(m, tb, tok, al, ac, root=b0, **kw)
        stale = (jnp.full((8, 2), 123.0, jnp.float32), jnp.full((8,), 7, jnp.int32))
        got_a, got_u = sweep.trajectory_backup(m, tb, tok, al, ac, root=b0, out=stale, **kw)
        assert stale[0].is_deleted()             # donated
        np.testing.assert_array_equal(np.asarray(got_a), np.asarray(ref_a))
        np.testing.assert_array_equal(np.asarray(got_u), np.asarray(ref_u))
        np.testing.assert_array_equal(np.asarray(got_a[:2]), np.asarray(al[:1].repeat(2, 0)))
    # the caller's transposed set (the sparse path's working set is built from it)
    t_a, t_u = sweep.trajectory_backup(m, tb, tok, al, ac, root=b0, support=2, alphas_t=al.T)
    np.testing.assert_array_equal(np.asarray(t_a), np.asarray(ref_a))
    np.testing.assert_array_equal(np.asarray(t_u), np.asarray(ref_u))
    with pytest.raises(ValueError, match="out must be"):
        sweep.trajectory_backup(m, tb, tok, al, ac, out=buffers.zero_rows(8, 2))


def test_initial_beliefs_are_b0s_children_and_the_corners(tiger):
    """Tiger's children of b0 by hand: listening gives (.85, .15) and (.15, .85);
    opening resets to (.5, .5) whatever is heard. Then the point masses. Fewer
    than ``4 A O`` beliefs allowed: no children; corners forced where they do not
    fit: an error naming the argument."""

    b0 = jnp.asarray(tiger.b0, jnp.float32)
    rows = expansion.initial_beliefs(tiger, b0, 8192, True, None)
    want = [[0.85, 0.15], [0.15, 0.85]] + [[0.5, 0.5]] * 4 + [[1.0, 0.0], [0.0, 1.0]]
    np.testing.assert_allclose(rows, want, atol=1e-6)
    assert rows.dtype == np.float32
    np.testing.assert_allclose(expansion.initial_beliefs(tiger, b0, 8192, True, False), want[:6],
                               atol=1e-6)
    np.testing.assert_allclose(expansion.initial_beliefs(tiger, b0, 23, True, None), want[6:])
    assert expansion.initial_beliefs(tiger, b0, 23, False, False).shape == (0, 2)
    with pytest.raises(ValueError, match="corner_beliefs"):
        expansion.initial_beliefs(tiger, b0, 2, False, True)


def test_corner_beliefs_value_states_the_trajectories_never_reach():
    """A fully observed random MDP in POMDP form (each state its own
    observation), started surely in state 0, whose states 2 and 3 cannot be
    reached from 0 or 1: a point mass's optimal value is then the MDP's, found
    here by value iteration on the arrays. With the corner beliefs PBVI's lower
    bound reaches it at every state; without them, not at the states that no
    trajectory visits."""
    from pomdpjax.models.tabular import TabularPOMDP

    rng = np.random.default_rng(3)
    S, A, g = 4, 2, 0.95
    T = rng.dirichlet(np.ones(S), size=(A, S))
    T[:, :2, 2:] = 0.0
    T[:, :2, :2] /= T[:, :2, :2].sum(-1, keepdims=True)
    R = np.broadcast_to(rng.normal(size=(A, S, 1)) * 5, (A, S, S)).copy()
    m = TabularPOMDP(T=jnp.asarray(T, jnp.float32),
                     O=jnp.asarray(np.broadcast_to(np.eye(S), (A, S, S)), jnp.float32),
                     R=jnp.asarray(R, jnp.float32), b0=jnp.asarray([1.0, 0.0, 0.0, 0.0]),
                     terminal=jnp.zeros(S, bool), discount=g)
    V = np.zeros(S)
    for _ in range(3000):
        V = np.max(R[:, :, 0] + g * T @ V, axis=0)
    eye = jnp.eye(S)
    # bounded by sweeps, not seconds: with the FIB as the upper bound the run
    # depends on the seed alone (it stops after 18 sweeps either way)
    run = dict(seed=0, tol=1e-3, upper_bound="fib", max_sweeps=100)
    on = pbvi(m, 1e6, corner_beliefs=True, **run)
    off = pbvi(m, 1e6, corner_beliefs=False, root_children=False, **run)
    v_on = np.asarray(jax.vmap(on.policy.value)(eye))
    v_off = np.asarray(jax.vmap(off.policy.value)(eye))
    np.testing.assert_allclose(v_on, V, atol=0.01)
    assert np.all(v_off <= V + 1e-3)
    assert v_off[3] < V[3] - 0.5


def test_sweep_covers_every_belief_over_many_blocks():
    """A Perseus sweep over a buffer of several row blocks (valid rows ending in
    the middle of one) leaves no valid belief below its old value, and scoring
    only the beliefs still pending after each batch gives the same set as
    scoring every belief (a belief scored too low would be backed up again, one
    scored too high would be left below its value). Dense and
    support-restricted scoring give the same set."""

    rng = np.random.default_rng(11)
    S, A, nO = 40, 3, 4
    T = _ring_transitions(rng, S, A)
    m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                               rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    M, n_valid = 3 * sweep.ROWS, 2 * sweep.ROWS + 17
    B = np.zeros((M, S), np.float32)
    for i in range(M):
        B[i, rng.choice(S, 3, replace=False)] = rng.dirichlet([1, 1, 1])
    valid = np.arange(M) < n_valid
    al = rng.normal(size=(7, S)).astype(np.float32)
    ac = rng.integers(0, A, 7).astype(np.int32)
    old = np.max(B[valid].astype(np.float64) @ al.astype(np.float64).T, 1)
    outs = []
    for sup in (None, expansion.support_bucket(6, S)):
        a_, u_, n, complete = sweep.perseus_sweep(m, jax.random.key(4), jnp.asarray(B),
                                             jnp.asarray(valid), jnp.asarray(al),
                                             jnp.asarray(ac), batch=8, support=sup)
        n = int(n)
        assert bool(complete)
        assert 0 < n <= M + 8
        vals = B[valid].astype(np.float64) @ np.asarray(a_[:n], np.float64).T
        assert np.all(vals.max(1) >= old - 1e-5)
        outs.append((np.asarray(a_[:n]), np.asarray(u_[:n])))
        ref = sweep.perseus_sweep(m, jax.random.key(4), jnp.asarray(B), jnp.asarray(valid),
                             jnp.asarray(al), jnp.asarray(ac), batch=8, support=sup,
                             pending_only=False)
        assert int(ref[2]) == n
        np.testing.assert_array_equal(np.asarray(ref[1][:n]), outs[-1][1])
        np.testing.assert_allclose(np.asarray(ref[0][:n]), outs[-1][0], atol=1e-6)
    np.testing.assert_allclose(outs[0][0], outs[1][0], atol=1e-5)
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_observation_restricted_backup_is_exact():
    """Scoring only the observations of non-zero probability gives the dense
    backup: on a batch of narrow beliefs (the restricted branch) and on a batch
    with a belief of wide observation support (the dense branch)."""

    rng = np.random.default_rng(4)
    S, A, nO = 30, 3, 12
    T = _ring_transitions(rng, S, A)
    O = np.zeros((A, S, nO))
    for a in range(A):   # each state emits one of two observations
        for s in range(S):
            O[a, s, [s % nO, (s + 5) % nO]] = rng.dirichlet([1, 1])
    m = pomdpjax.tabular_pomdp(T, O, rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    narrow = np.zeros((4, S), np.float32)
    narrow[np.arange(4), rng.choice(S, 4, replace=False)] = 1.0   # point beliefs: <= 4 obs
    wide = np.vstack([narrow, np.full((1, S), 1.0 / S, np.float32)])
    al = jnp.asarray(rng.normal(size=(9, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 9), jnp.int32)
    assert expansion.obs_bucket(np.array([2, 3, 4, 4]), nO) == 4
    assert expansion.obs_bucket(np.array([7, 8]), nO) is None          # 8 > 12 / 2: dense
    for B in (narrow, wide):
        B = jnp.asarray(B)
        dense = _point_backup(m, B, al, ac)
        few = _point_backup(m, B, al, ac, obs_support=4)
        for x, y in zip(dense, few):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    B = jnp.asarray(wide)
    valid = jnp.ones(5, bool)
    d = sweep.perseus_sweep(m, jax.random.key(1), B, valid, al, ac, batch=2)
    f = sweep.perseus_sweep(m, jax.random.key(1), B, valid, al, ac, batch=2, obs_support=4)
    assert int(d[2]) == int(f[2]) > 0
    np.testing.assert_allclose(np.asarray(d[0][:int(d[2])]), np.asarray(f[0][:int(d[2])]), atol=1e-5)
    tb, tok = B[:4].reshape(2, 2, S), jnp.ones((2, 2), bool)
    d = sweep.trajectory_backup(m, tb, tok, al, ac)
    f = sweep.trajectory_backup(m, tb, tok, al, ac, obs_support=4)
    np.testing.assert_allclose(np.asarray(d[0]), np.asarray(f[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(d[1]), np.asarray(f[1]))


def _few_observation_model(seed=4, S=30, A=3, nO=12):
    """Each state moves to itself or one neighbour and emits one of two
    observations (of ``nO``)."""
    rng = np.random.default_rng(seed)
    T = _ring_transitions(rng, S, A)
    O = np.zeros((A, S, nO))
    for a in range(A):
        for s in range(S):
            O[a, s, [s % nO, (s + 5) % nO]] = rng.dirichlet([1, 1])
    return pomdpjax.tabular_pomdp(T, O, rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9), rng


def test_vectors_built_from_each_states_observations_are_exact():
    """Building the best action's vector from the observations each state can
    emit (``obs_per_state``) gives the vectors built over all observations."""
    from pomdpjax.solvers.pbvi import observations_per_state

    m, rng = _few_observation_model()
    S = m.num_states
    assert observations_per_state(m) == 2                     # 2 of 12
    dense_obs = pomdpjax.tabular_pomdp(np.asarray(m.T), np.full((3, S, 12), 1.0 / 12),
                                       np.asarray(m.R)[..., 0], np.asarray(m.b0), 0.9)
    assert observations_per_state(dense_obs) is None          # 12 of 12
    B = np.zeros((5, S), np.float32)
    B[np.arange(4), rng.choice(S, 4, replace=False)] = 1.0
    B[4] = 1.0 / S
    al = jnp.asarray(rng.normal(size=(9, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, 3, 9), jnp.int32)
    for obs_support in (None, 4):
        full = _point_backup(m, jnp.asarray(B), al, ac, obs_support=obs_support)
        few = _point_backup(m, jnp.asarray(B), al, ac, obs_support=obs_support, obs_per_state=2)
        np.testing.assert_allclose(np.asarray(full[0]), np.asarray(few[0]), atol=1e-5)
        for x, y in zip(full[1:], few[1:]):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)


def test_one_successor_support_counts_merged_states_once():
    """With one successor per state the predicted support is the image of the
    belief's; where two states move to the same one, it is counted once, so
    the support-restricted backup still equals the dense one."""
    from pomdpjax.models.sparse import to_sparse

    rng = np.random.default_rng(11)
    S, A, nO = 64, 2, 2
    T = np.zeros((A, S, S))
    T[0, np.arange(S), np.arange(S) // 2] = 1.0              # pairs merge
    T[1, np.arange(S), np.minimum(np.arange(S) + 1, S - 1)] = 1.0   # the last two merge
    m = to_sparse(pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                                         rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9))
    assert m.num_successors == 1
    B = np.zeros((4, S), np.float32)
    B[0, [10, 11, 30, 31]] = 0.25                            # 10, 11 -> 5 and 30, 31 -> 15
    B[1, [S - 2, S - 1, 3]] = [0.5, 0.25, 0.25]
    B[2, rng.choice(S, 9, replace=False)] = rng.dirichlet(np.ones(9))
    B[3, 7] = 1.0
    al = jnp.asarray(rng.normal(size=(7, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 7), jnp.int32)
    dense = _point_backup(m, jnp.asarray(B), al, ac)
    sparse = _point_backup(m, jnp.asarray(B), al, ac, 16)
    for x, y in zip(dense, sparse):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    # with predecessor lists the prediction is taken at the successors only
    # (``structure.predict_at``), with the observations' probabilities summed from those
    # entries where ``obs_support`` needs them; and with lists of the live
    # states only, where a terminal state has too many predecessors

    mp = structure.with_predecessor_lists(m)
    assert isinstance(mp, structure.Predecessors) and mp.prev_exact
    for obs_support in (None, nO):
        got = _point_backup(mp, jnp.asarray(B), al, ac, 16, obs_support=obs_support)
        for x, y in zip(dense, got):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    T2 = T.copy()
    T2[0, ::2] = 0.0
    T2[0, ::2, S - 1] = 1.0                                  # 32 states can end under 0
    T2[:, S - 1] = 0.0
    T2[:, S - 1, S - 1] = 1.0
    term = np.zeros(S, bool)
    term[S - 1] = True
    m2 = to_sparse(pomdpjax.tabular_pomdp(T2, np.asarray(m.O), rng.normal(size=(A, S)),
                                          np.full(S, 1.0 / S), 0.9, terminal=term))
    mp2 = structure.with_predecessor_lists(m2)
    assert isinstance(mp2, structure.Predecessors) and not mp2.prev_exact
    al2 = jnp.where(jnp.asarray(term)[None], 0.0, al)
    want = _point_backup(m2, jnp.asarray(B), al2, ac)
    for obs_support in (None, nO):
        got = _point_backup(mp2, jnp.asarray(B), al2, ac, 16, obs_support=obs_support)
        for x, y in zip(want, got):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)


def test_lower_support_leaves_the_few_wide_beliefs_to_dense_backups():

    tag_like = np.array([870] + [28] * 639)
    assert expansion.lower_support(tag_like, 870, "unset") == 32       # b0 alone is wide
    assert expansion.lower_support(tag_like, 870, 64) == 64            # it only grows
    assert expansion.lower_support(tag_like, 870, None) is None        # dense stays dense
    # RockSample-like: a wide belief costs S / k times a narrow one, so k covers all
    assert expansion.lower_support(np.array([256] * 10 + [128] * 630), 12800, "unset") == 256
    assert expansion.lower_support(np.array([40, 50, 60]), 60, "unset") is None
    assert expansion.lower_support(np.array([], int), 60, "unset") is None


def test_wide_beliefs_are_scored_densely_in_sweeps_and_left_out_of_trajectories():
    """With a support too small for one belief (the uniform one), the sweep backs
    that belief up densely and computes its value densely: with every belief in
    one batch it gives the dense sweep's value function exactly. The trajectory
    backup leaves the wide belief out."""

    m, rng = _few_observation_model(seed=7)
    S = m.num_states
    B = np.zeros((6, S), np.float32)
    for i in range(5):
        B[i, rng.choice(S, 3, replace=False)] = rng.dirichlet([1, 1, 1])
    B[5] = 1.0 / S
    widths = np.asarray(expansion.widths_and_keys(m, jnp.asarray(B))[0])
    T = np.asarray(m.T)
    want = [max(int((b > 0).sum()), max(int(((b @ T[a]) > 0).sum()) for a in range(3)))
            for b in B]
    np.testing.assert_array_equal(widths, want)
    assert widths[:5].max() <= 6 and widths[5] == S
    wide = jnp.asarray(widths > 16)
    wide_idx = jnp.asarray(np.r_[np.flatnonzero(widths > 16), np.zeros(15, int)], jnp.int32)
    al = jnp.asarray(rng.normal(size=(9, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, 3, 9), jnp.int32)
    Bj, valid = jnp.asarray(B), jnp.ones(6, bool)
    key = jax.random.key(3)
    d = sweep.perseus_sweep(m, key, Bj, valid, al, ac, batch=6)
    w = sweep.perseus_sweep(m, key, Bj, valid, al, ac, batch=6, support=16, wide=wide,
                       wide_idx=wide_idx)

    def values(out):
        return np.max(B.astype(np.float64) @ np.asarray(out[0][:int(out[2])], np.float64).T, 1)

    assert bool(d[3]) and bool(w[3])
    np.testing.assert_allclose(values(w), values(d), atol=1e-5)
    old = np.max(B.astype(np.float64) @ np.asarray(al, np.float64).T, 1)
    assert np.all(values(w) >= old - 1e-5)
    # smaller batches: the wide belief comes last, in a batch of its own
    w2 = sweep.perseus_sweep(m, key, Bj, valid, al, ac, batch=2, support=16, wide=wide,
                        wide_idx=wide_idx)
    assert np.all(values(w2) >= old - 1e-5)
    tb = Bj.reshape(3, 2, S)
    tok = jnp.ones((3, 2), bool)
    got = sweep.trajectory_backup(m, tb, tok, al, ac, support=16, wide=wide.reshape(3, 2))
    ref = sweep.trajectory_backup(m, tb, tok & ~wide.reshape(3, 2), al, ac)
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(ref[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(ref[1]))


def test_dense_model_with_few_successors_is_solved_as_successor_lists():
    """pbvi converts a large dense model with sparse rows of T, and only that."""

    rng = np.random.default_rng(6)
    S, A = 256, 2
    T = _ring_transitions(rng, S, A)
    m = pomdpjax.tabular_pomdp(T, np.full((A, S, 2), 0.5), rng.normal(size=(A, S)),
                               np.full(S, 1.0 / S), 0.9)
    sp = structure.with_successor_lists(m)
    assert sp.num_successors == 2
    np.testing.assert_allclose(np.asarray(sp.to_dense().T), T, atol=1e-6)
    b = jnp.asarray(rng.dirichlet(np.ones(S)), jnp.float32)
    np.testing.assert_allclose(np.asarray(sp.predict(b, 1)), np.asarray(m.predict(b, 1)), atol=1e-6)
    assert structure.with_successor_lists(sp) is sp                      # already sparse
    dense_rows = pomdpjax.tabular_pomdp(np.full((A, S, S), 1.0 / S), np.full((A, S, 2), 0.5),
                                        np.zeros((A, S)), np.full(S, 1.0 / S), 0.9)
    assert structure.with_successor_lists(dense_rows) is dense_rows      # rows not sparse


def test_fast_argmax_matches_jnp_argmax():
    """The solver's max-then-min-index argmax is jnp.argmax (first maximum on ties)."""

    rng = np.random.default_rng(5)
    for shape in [(7,), (4, 9), (3, 5, 16)]:
        x = rng.integers(-3, 3, size=shape).astype(np.float32)   # many ties
        np.testing.assert_array_equal(np.asarray(kernels.argmax(jnp.asarray(x))), np.argmax(x, axis=-1))
    x = np.full((2, 4), -np.inf, np.float32)
    np.testing.assert_array_equal(np.asarray(kernels.argmax(jnp.asarray(x))), [0, 0])


def test_sparse_support_bound_and_dedupe():
    """The sparse model's support bound is at least the exact predicted support (and
    equal to it for deterministic transitions); buffers.dedupe drops exact repeats only."""
    from pomdpjax.models.sparse import to_sparse

    rng = np.random.default_rng(5)
    S, A, nO = 30, 3, 2
    for det in (False, True):
        T = np.zeros((A, S, S))
        for a in range(A):
            for s in range(S):
                nxt = [(s + 1 + a) % S] if det else [s, (s + 1 + a) % S]
                T[a, s, nxt] = rng.dirichlet(np.ones(len(nxt)))
        m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                                   rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
        B = np.zeros((5, S), np.float32)
        for i in range(5):
            B[i, rng.choice(S, 4, replace=False)] = rng.dirichlet(np.ones(4))
        exact = int(expansion.dense_pred_support(m, jnp.asarray(B)))
        bound = int(expansion.max_pred_support(to_sparse(m), jnp.asarray(B)))
        assert bound >= exact and (bound == exact if det else bound == 8)
    al = np.array([[1.0, 0.0], [1.0, -0.0], [2.0, 3.0], [1.0, 0.0]], np.float32)
    ac = np.array([0, 1, 2, 3])
    d_al, d_ac = buffers.dedupe(al, ac)
    np.testing.assert_array_equal(d_al, [[1.0, 0.0], [2.0, 3.0]])
    np.testing.assert_array_equal(d_ac, [0, 2])
    # rows that agree on every fingerprinted entry but differ elsewhere are kept
    W = 4 * buffers.FINGERPRINT
    big = np.zeros((5, W), np.float32)
    big[1, 1] = 1.0                      # off the fingerprint's columns (0, ~4, ...)
    big[2] = -0.0                        # the same as row 0
    big[3, 1] = 1.0                      # the same as row 1
    big[4, 2] = 2.0
    d_al, d_ac = buffers.dedupe(big, np.arange(5))
    np.testing.assert_array_equal(d_ac, [0, 1, 4])
    arch = buffers.VectorArchive()
    arch.add(big[:2], np.arange(2))
    arch.add(big[1:], np.arange(1, 5))
    a_al, a_ac = arch.arrays()
    np.testing.assert_array_equal(a_ac, [0, 1, 4])
    np.testing.assert_array_equal(a_al, big[[0, 1, 4]])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 40), chunks=st.integers(1, 4))
def test_dedupe_and_archive_match_a_pairwise_reference(seed, n, chunks):
    """buffers.dedupe keeps the first occurrence of each distinct row, in order, and an
    archive fed the rows in chunks holds the same rows: checked against a plain
    pairwise comparison, on rows built from a few bases with changes on and off
    the fingerprinted columns (so keys collide while rows differ) and -0.0."""

    rng = np.random.default_rng(seed)
    W = 2 * buffers.FINGERPRINT + 3
    bases = rng.choice([0.0, 1.0, 2.5], size=(3, W)).astype(np.float32)
    rows = bases[rng.integers(0, 3, n)].copy()
    for i in range(n):
        r = rng.integers(0, 4)
        if r == 1:
            rows[i, rng.integers(0, W)] = rng.choice([-1.0, 7.0])
        elif r == 2:
            rows[i] = np.where(rows[i] == 0.0, np.float32(-0.0), rows[i])
    acts = np.arange(n)
    ref: list[int] = []
    for i in range(n):
        if not any(np.array_equal(rows[j], rows[i]) for j in ref):
            ref.append(i)
    d_al, d_ac = buffers.dedupe(rows, acts)
    np.testing.assert_array_equal(d_ac, ref)
    np.testing.assert_array_equal(d_al, rows[ref])
    arch = buffers.VectorArchive()
    for part in np.array_split(np.arange(n), chunks):
        arch.add(rows[part], acts[part])
    a_al, a_ac = arch.arrays()
    np.testing.assert_array_equal(a_ac, ref)
    np.testing.assert_array_equal(a_al, rows[ref])


def test_batched_sparse_prediction_matches_one_belief_at_a_time():
    """PBVI's row scatter (16 or more beliefs) gives each belief's own prediction."""
    from pomdpjax.models.sparse import to_sparse

    rng = np.random.default_rng(4)
    S, A = 30, 2
    T = np.zeros((A, S, S))
    for a in range(A):   # two successors each, shared between neighbours
        for s in range(S):
            T[a, s, [s // 2, (s + 3) % S]] = rng.dirichlet([1, 1])
    m = to_sparse(pomdpjax.tabular_pomdp(T, np.full((A, S, 2), 0.5), rng.normal(size=(A, S)),
                                         np.full(S, 1.0 / S), 0.9))
    B = jnp.asarray(rng.dirichlet(np.ones(S), size=20), jnp.float32)
    for a in range(A):
        one = jax.vmap(lambda b: m.predict(b, a))(B)
        np.testing.assert_allclose(np.asarray(kernels.predict_all(m, B, a)), np.asarray(one), atol=1e-6)
        np.testing.assert_allclose(np.asarray(one), np.asarray(B) @ T[a], atol=1e-5)


def _brute_force_backup(T, Om, R, term, gamma, B, al):
    """The point-based backup by explicit loops (numpy, float64): for each belief,
    each action and each observation the best vector on the belief's non-terminal
    mass, the backed-up vector, and the best action by its value at the belief."""
    A, S = R.shape
    out_a, out_u, out_v = [], [], []
    for b in B:
        live = np.where(term, 0.0, b)
        best = None
        for a in range(A):
            pred = live @ T[a]
            fut = np.zeros(S)
            for o in range(Om.shape[2]):
                n = int(np.argmax(al @ (pred * Om[a, :, o])))
                fut += Om[a, :, o] * al[n]
            alpha = np.where(term, 0.0, R[a] + gamma * T[a] @ fut)
            v = float(b @ alpha)
            if best is None or v > best[2] + 1e-9:
                best = (alpha, a, v)
        out_a.append(best[0]); out_u.append(best[1]); out_v.append(best[2])
    return np.array(out_a), np.array(out_u), np.array(out_v)


@pytest.mark.parametrize("vectorised", [True, False])
def test_point_backup_matches_brute_force_with_terminal_states(vectorised, monkeypatch):
    """The backup builds only the best action's vector from per-observation scores;
    it must equal the explicit backup, on a model whose terminal state moves on
    (its mass must not count) and on both the batched-actions and scan paths."""

    if not vectorised:
        monkeypatch.setattr(kernels, "vectorise_actions", lambda *a, **k: False)
    rng = np.random.default_rng(5)
    S, A, nO, gamma = 7, 3, 3, 0.9
    T = rng.dirichlet(np.ones(S), size=(A, S))
    T[:, S - 1] = np.eye(S)[0]                    # the terminal state resets to state 0
    Om = rng.dirichlet(np.ones(nO), size=(A, S))
    R = rng.normal(size=(A, S))
    term = np.zeros(S, bool)
    term[S - 1] = True
    m = pomdpjax.tabular_pomdp(T, Om, R, np.full(S, 1.0 / S), gamma, terminal=term)
    B = rng.dirichlet(np.ones(S), size=8)
    al = np.where(term, 0.0, rng.normal(size=(6, S)))       # vectors are 0 on terminal states
    ac = rng.integers(0, A, 6)
    got = _point_backup(m, jnp.asarray(B, jnp.float32), jnp.asarray(al, jnp.float32),
                                 jnp.asarray(ac, jnp.int32))
    want = _brute_force_backup(T, Om, np.asarray(masked_reward(m)), term, gamma, B, al)
    np.testing.assert_allclose(np.asarray(got[0]), want[0], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(got[1]), want[1])
    np.testing.assert_allclose(np.asarray(got[2]), want[2], atol=1e-4)


@pytest.mark.parametrize("sparse", [False, True])
def test_blind_vectors_match_the_linear_solve_from_below(sparse):
    """Each blind vector is "always do a" evaluated exactly, ``(I - g T_a) alpha =
    r_a`` with terminal states' values fixed at 0 (numpy's solver), approached
    from below: never above it, within ``tol / (1 - g)`` of it, on actions whose
    rewards differ in sign and scale (so their loops take different counts)."""
    from pomdpjax.models.sparse import to_sparse

    rng = np.random.default_rng(11)
    S, A, nO, gamma = 9, 4, 2, 0.93
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    R = rng.normal(size=(A, S)) * np.array([0.1, 1.0, 10.0, 3.0])[:, None]
    R[1] = np.abs(R[1])                               # one action never loses
    term = np.zeros(S, bool)
    term[S - 1] = True
    m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)), R,
                               np.full(S, 1.0 / S), gamma, terminal=term)
    if sparse:
        m = to_sparse(m)
    r = np.asarray(masked_reward(m), np.float64)
    live = ~term
    tol = 1e-4
    al, iters = bounds.blind_vectors(m, np.float32(tol), 10_000)
    for a in range(A):
        Tl = T[a][np.ix_(live, live)]                 # terminal successors are worth 0
        want = np.zeros(S)
        want[live] = np.linalg.solve(np.eye(live.sum()) - gamma * Tl, r[a, live])
        got = np.asarray(al[a], np.float64)
        assert np.all(got <= want + 1e-4), a
        np.testing.assert_allclose(got, want, atol=tol / (1 - gamma) + 1e-4)
    assert len(set(np.asarray(iters).tolist())) > 1   # each action stops on its own
    pol = blind_lower_bound(m, tol=tol)
    np.testing.assert_array_equal(np.asarray(pol.actions), np.arange(A))


def test_actions_with_the_same_transitions_share_their_prediction():
    """``transition_groups`` finds actions with identical transition rows, and a
    backup that predicts once per group gives the per-action backup exactly."""
    from pomdpjax.solvers.pbvi import transition_groups

    rng = np.random.default_rng(7)
    S, A, nO = 12, 4, 3
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    T[3] = T[1]                                   # action 3 moves the state as action 1 does
    T[2] = np.eye(S)                              # action 2 is a pure sensing action
    m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                               rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    groups = transition_groups(m)
    assert groups == ((0,), (1, 3), (2,))
    assert transition_groups(pomdpjax.tabular_pomdp(
        rng.dirichlet(np.ones(S), size=(2, S)), rng.dirichlet(np.ones(nO), size=(2, S)),
        rng.normal(size=(2, S)), np.full(S, 1.0 / S), 0.9)) is None
    B = jnp.asarray(rng.dirichlet(np.ones(S), size=5), jnp.float32)
    al = jnp.asarray(rng.normal(size=(6, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 6), jnp.int32)
    for support in (None, 8):     # dense scoring, and on each belief's 8 largest entries
        plain = _point_backup(m, B, al, ac, support)
        grouped = _point_backup(m, B, al, ac, support, groups=groups)
        for x, y in zip(plain, grouped):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_rows_dot_loop_and_einsum_agree_with_numpy(monkeypatch):
    """The sparse scores ``sum_k w[m, .., k] table_t[idx[m, k]]``, by one gather
    and einsum and by the loop over the support, against numpy; and the support
    backup with every score looped agrees with the dense backup."""

    rng = np.random.default_rng(3)
    M, X, K, S, N = 5, 3, 11, 30, 7
    w = rng.normal(size=(M, X, K)).astype(np.float32)
    idx = rng.integers(0, S, size=(M, K)).astype(np.int32)
    tab = rng.normal(size=(S, N)).astype(np.float32)
    want = np.einsum("mxk,mkn->mxn", w, tab[idx])
    for limits in ((1 << 30, 1 << 30), (0, 0)):             # einsum, then loop
        monkeypatch.setattr(kernels, "LOOP_ELEMENTS", limits)
        got = kernels.rows_dot(jnp.asarray(w), jnp.asarray(idx), jnp.asarray(tab))
        assert got.shape == (M, X, N)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
        one = kernels.rows_dot(jnp.asarray(w[:, 0]), jnp.asarray(idx), jnp.asarray(tab))
        assert one.shape == (M, N)
        np.testing.assert_allclose(np.asarray(one), want[:, 0], rtol=1e-5, atol=1e-5)
    m, B, al, ac = _ring_problem(rng)
    dense = _point_backup(m, B, al, ac)
    looped = _point_backup(m, B, al, ac, 16)
    for x, y in zip(dense, looped):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)


def test_backup_by_groups_matches_the_loop_over_actions(monkeypatch):
    """Actions run as batches of their transition groups (sharing prediction and
    gathered rows) where all actions at once would be too large, or as loops
    over each group's actions: the same backup either way, ties going to the
    first action even where the loops visit a later action first."""
    from pomdpjax.solvers import pbvi as pbvi_mod

    rng = np.random.default_rng(8)
    S, A, nO = 16, 5, 2
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    T[2:] = np.eye(S)                             # three sensing actions: one group
    m = pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                               rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    groups = pbvi_mod.transition_groups(m)
    assert groups == ((0,), (1,), (2, 3, 4))
    B = jnp.asarray(rng.dirichlet(np.ones(S), size=6), jnp.float32)
    al = jnp.asarray(rng.normal(size=(7, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 7), jnp.int32)
    # a budget that the grouped batches fit and all five actions at once do not
    limit = 3 * 6 * S * 7                         # the largest group's [3, M, K, N] rows
    assert kernels.vectorise_actions(m, 6, 7, None, groups, max_elements=limit)
    assert not kernels.vectorise_actions(m, 6, 7, None, None, max_elements=limit)
    orig = kernels.vectorise_actions
    for support in (None, 8):
        monkeypatch.setattr(kernels, "vectorise_actions",
                            lambda *a, **k: orig(*a, **k, max_elements=limit))
        grouped = _point_backup(m, B, al, ac, support, groups=groups)
        monkeypatch.setattr(kernels, "vectorise_actions", lambda *a, **k: False)
        looped = _point_backup(m, B, al, ac, support, groups=groups)
        plain = _point_backup(m, B, al, ac, support)
        for x, y, z in zip(grouped, looped, plain):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(np.asarray(x), np.asarray(z), rtol=1e-6, atol=1e-6)
        if support is not None:
            # the scores looped over the support (no rows gathered, so the
            # grouped batches are taken whatever their size), batched by group
            small = 3 * 6 * nO * S                # the group's [3, M, O, S] successors
            assert not orig(m, 6, 7, support, groups, max_elements=small)
            monkeypatch.setattr(kernels, "LOOP_ELEMENTS", (0, 0))
            assert orig(m, 6, 7, support, groups, max_elements=small)
            monkeypatch.setattr(kernels, "vectorise_actions",
                                lambda *a, **k: orig(*a, **k, max_elements=small))
            batched = _point_backup(m, B, al, ac, support, groups=groups)
            for x, y in zip(grouped, batched):
                np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)
            monkeypatch.undo()
    # every action ties (zero rewards and vectors); action 2 moves as action 0
    # does, so the loops visit the single actions 1, 3, 4 before the group (0, 2)
    T2 = T.copy()
    T2[2] = T2[0]
    T2[3], T2[4] = T2[1] @ T2[1], np.eye(S)
    m2 = pomdpjax.tabular_pomdp(T2, rng.dirichlet(np.ones(nO), size=(A, S)), np.zeros((A, S)),
                                np.full(S, 1.0 / S), 0.9)
    g2 = pbvi_mod.transition_groups(m2)
    assert g2 == ((0, 2), (1,), (3,), (4,))
    zero = jnp.zeros((3, S), jnp.float32)
    got = _point_backup(m2, B, zero, ac[:3], None, groups=g2)
    monkeypatch.setattr(kernels, "vectorise_actions", orig)
    want = _point_backup(m2, B, zero, ac[:3], None)
    np.testing.assert_array_equal(np.asarray(want[1]), 0)
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))


def test_belief_keys_match_rows_equal_after_rounding():
    """Rows equal to 6 decimals share a key; rows that differ do not (here, 2,000
    distinct beliefs, some of them a single entry apart)."""

    rng = np.random.default_rng(11)
    B = rng.dirichlet(np.ones(30) * 0.2, size=2000).astype(np.float32)
    B[1] = B[0]
    B[1, 3] += 1e-4
    B[1, 4] -= 1e-4                               # one entry pair apart
    grid = np.round(B[:5].astype(np.float64), 6).astype(np.float32)    # on the 1e-6 grid
    near = grid + np.float32(1e-7) * (np.arange(30) % 2)               # well within it
    keys = expansion.keys_to_int(expansion.belief_keys(jnp.asarray(np.concatenate([B, B[:5], grid, near]))))
    assert len(set(keys[:2000])) == 2000
    assert keys[2000:2005] == keys[:5]
    assert keys[2010:] == keys[2005:2010]


def test_live_predecessor_lists_serve_the_backups():
    """A terminal state with more predecessors than the cap: the lists cover the
    live states only (``prev_exact`` False). ``predict`` stays the exact
    scatter, the backups' live predictions agree with it on every live state,
    and a backup against vectors that are 0 at terminal states is unchanged."""
    from pomdpjax.models import sparse_tabular_pomdp

    rng = np.random.default_rng(4)
    S, A, K, nO = 40, 3, 2, 2
    ns = rng.integers(0, S - 1, (A, S, K))
    ns[0, ::2, 0] = S - 1                         # half the states can end under action 0
    ns[:, S - 1] = S - 1                          # the terminal state is absorbing
    pr = rng.dirichlet(np.ones(K), size=(A, S))
    Om = rng.dirichlet(np.ones(nO), size=(A, S))
    term = np.zeros(S, bool)
    term[S - 1] = True
    m = sparse_tabular_pomdp(ns, pr, Om, rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.95,
                             terminal=term)
    mp = structure.with_predecessor_lists(m, max_in=12)
    assert mp is not m and not mp.prev_exact
    B = np.zeros((20, S), np.float32)
    for r in B:
        r[rng.choice(S - 1, 6, replace=False)] = rng.dirichlet(np.ones(6))
    B = jnp.asarray(B)
    for a in range(A):
        np.testing.assert_allclose(np.asarray(mp.predict(B[0], a)),
                                   np.asarray(m.predict(B[0], a)), atol=1e-6)
        np.testing.assert_allclose(np.asarray(kernels.predict_all(mp, B, a, live=True))[:, :S - 1],
                                   np.asarray(kernels.predict_all(m, B, a))[:, :S - 1], atol=1e-6)
    al = jnp.asarray(np.where(term, 0.0, rng.normal(size=(9, S))), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 9), jnp.int32)
    for x, y in zip(_point_backup(mp, B, al, ac), _point_backup(m, B, al, ac)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)


def test_default_exploration_follows_the_observations_per_state(tiger):
    """24 trajectories of 1.5 / (1 - g) steps per expansion, p_upper 0.3 and the
    two-then-one sweeps rule where every state emits at most a quarter of the
    observations, 8 of 2 / (1 - g) steps, 0.5 and one sweep per expansion
    otherwise (Tiger: both observations in every state); explicit values are
    kept, and the default p_upper leaves room for eps_random."""
    rng = np.random.default_rng(2)
    S, A, nO = 6, 2, 4
    Om = np.zeros((A, S, nO))
    Om[:, np.arange(S), np.arange(S) % nO] = 1.0          # one observation per state
    m = pomdpjax.tabular_pomdp(rng.dirichlet(np.ones(S), size=(A, S)), Om,
                               rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9)
    info = pbvi(m, 30.0, max_sweeps=2).info
    assert (info["trajectories"], info["p_upper"], info["depth"]) == (24, 0.3, 15)
    info = pbvi(m, 30.0, max_sweeps=2, num_trajectories=8, p_upper=0.1, depth=7).info
    assert (info["trajectories"], info["p_upper"], info["depth"]) == (8, 0.1, 7)
    info = pbvi(tiger, 30.0, max_sweeps=2).info
    assert (info["trajectories"], info["p_upper"], info["sweeps_per_expansion"],
            info["depth"]) == (8, 0.5, 1, 40)
    r = pbvi(tiger, 30.0, max_sweeps=2, sweeps_per_expansion=2)
    assert r.info["sweeps_per_expansion"] == 2
    with pytest.raises(ValueError, match="sweeps_per_expansion"):
        pbvi(tiger, 30.0, max_sweeps=2, sweeps_per_expansion="often")
    assert pbvi(tiger, 30.0, max_sweeps=2, eps_random=0.8).info["p_upper"] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="eps_random"):
        pbvi(tiger, 30.0, max_sweeps=2, eps_random=1.5)


def _one_successor_problem(seed: int):
    """A random one-successor sparse model (64 states, many sharing a successor)
    with a b0 over 8 states, 32 random vectors and actions, and random upper
    Q-vectors: ``(model, b0 float64[S], alphas, actions, q_upper)``."""
    from pomdpjax.models import sparse_tabular_pomdp

    rng = np.random.default_rng(seed)
    S, A, nO = 64, 3, 2
    ns = rng.integers(0, S, (A, S, 1))
    b0 = np.zeros(S)
    b0[rng.choice(S, 8, replace=False)] = rng.dirichlet(np.ones(8))
    m = sparse_tabular_pomdp(ns, np.ones((A, S, 1)), rng.dirichlet(np.ones(nO), size=(A, S)),
                             rng.normal(size=(A, S)), b0, 0.95)
    al = jnp.asarray(rng.normal(size=(32, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 32), jnp.int32)
    q_up = jnp.asarray(rng.normal(size=(A, S)), jnp.float32)
    return m, b0, al, ac, q_up


def test_expansion_on_supports_matches_the_dense_expansion():
    """With one successor per state a belief's support never grows along a
    trajectory, so the lower bound's greedy action from its ``support``
    largest entries is the dense one, and the trajectories are the same."""

    m, b0, al, ac, q_up = _one_successor_problem(9)
    args = (m, jax.random.key(1), (al, ac), q_up, jnp.asarray(b0, jnp.float32),
            jnp.float32(0.05), jnp.float32(0.3))
    dense = expansion.simulate_beliefs(*args, num_traj=8, depth=12)
    sparse = expansion.simulate_beliefs(*args, num_traj=8, depth=12, support=16)
    for x, y in zip(dense[:3], sparse[:3]):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    # the tracked supports (sorted, repeats allowed) cover every belief's support
    assert dense[3] is None
    bs, sups = np.asarray(sparse[0]), np.asarray(sparse[3])
    assert sups.shape == (12, 8, 16) and np.all(np.diff(sups, axis=-1) >= 0)
    for t in range(12):
        for k in range(8):
            assert set(np.flatnonzero(bs[t, k])) <= set(sups[t, k].tolist())


def test_trajectory_backup_on_tracked_supports_matches_top_k():
    """The supports the expansion tracks for a one-successor model (repeats
    allowed) give the trajectory backup the same vectors as its own top_k, and
    the sparse backup the dense one's values."""

    m, b0, al, ac, q_up = _one_successor_problem(12)   # states share successors
    bs, ok, _, sups = expansion.simulate_beliefs(m, jax.random.key(2), (al, ac), q_up,
                                        jnp.asarray(b0, jnp.float32), np.float32(0.2),
                                        np.float32(0.3), num_traj=6, depth=10, support=16)
    assert np.any(np.diff(np.asarray(sups), axis=-1) == 0)   # repeats occur
    own = sweep.trajectory_backup(m, bs, ok, al, ac, support=16)
    tracked = sweep.trajectory_backup(m, bs, ok, al, ac, support=16, traj_support=sups)
    dense = sweep.trajectory_backup(m, bs, ok, al, ac)
    np.testing.assert_allclose(np.asarray(tracked[0]), np.asarray(own[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(tracked[1]), np.asarray(own[1]))
    # the dense backup's values (not its vectors: where two candidates tie at a
    # belief, either is the backup, and float rounding picks one)
    B = np.asarray(bs).reshape(-1, np.asarray(bs).shape[-1])[np.asarray(ok).reshape(-1)]
    np.testing.assert_allclose((B @ np.asarray(tracked[0]).T).max(1),
                               (B @ np.asarray(dense[0]).T).max(1), atol=1e-4)


def test_pbvi_same_seed_same_vectors_without_the_time_share(tiger):
    """Apart from the sawtooth's time share (a share of seconds), nothing in PBVI
    depends on the clock: with the FIB upper bound, the same seed and the same
    number of sweeps give the same vectors and bounds."""
    runs = [pbvi(tiger, 60.0, seed=3, tol=0.0, max_sweeps=12, upper_bound="fib") for _ in range(2)]
    np.testing.assert_array_equal(np.asarray(runs[0].policy.alphas), np.asarray(runs[1].policy.alphas))
    assert [h[1:] for h in runs[0].history] == [h[1:] for h in runs[1].history]
    assert runs[0].iterations == runs[1].iterations


def _bellman_values(T, Om, R, gamma, al, B):
    """``H V (b)`` at each row of ``B`` for ``V(b) = max_i al_i . b``, by explicit
    loops over actions and observations (numpy, float64; no terminal states):
    ``max_a R_a . b + g sum_o max_i al_i . (b T_a * O_a[:, o])``."""
    out = []
    for b in B:
        best = -np.inf
        for a in range(T.shape[0]):
            pred = b @ T[a]
            v = R[a] @ b + gamma * sum(np.max(al @ (pred * Om[a, :, o])) for o in range(Om.shape[2]))
            best = max(best, v)
        out.append(best)
    return np.asarray(out)


def test_pbvi_policy_vectors_are_uniformly_improvable():
    """With ``policy_vectors="all"`` the policy's value function satisfies
    ``V <= H V`` at every belief (so its greedy policy earns at least ``V``); the
    last sweep's set alone does not on this model, at a belief off the set."""
    rng = np.random.default_rng(2)
    S, A, nO, gamma = 8, 3, 3, 0.95
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    Om = rng.dirichlet(np.ones(nO) * 0.5, size=(A, S))
    R = rng.normal(size=(A, S))
    m = pomdpjax.tabular_pomdp(T, Om, R, np.full(S, 1.0 / S), gamma)
    B = np.concatenate([rng.dirichlet(np.ones(S) * 0.3, size=300), np.eye(S)])
    # (16 trajectories, p_upper 0.3 and the "auto" sweeps: a run whose last
    # sweep's set is a witness)
    runs = {pv: pbvi(m, 60.0, seed=0, max_beliefs=20, upper_bound="fib", max_sweeps=40,
                     num_trajectories=16, p_upper=0.3, sweeps_per_expansion="auto",
                     policy_vectors=pv, backend="xla")
            for pv in ("all", "final")}
    gaps = {}
    for pv, r in runs.items():
        al = np.asarray(r.policy.alphas, np.float64)
        gaps[pv] = float(np.max((B @ al.T).max(1) - _bellman_values(T, Om, R, gamma, al, B)))
    assert gaps["all"] <= 1e-4, gaps
    assert gaps["final"] > 1e-3, gaps              # the witness: Perseus's set is not
    a, f = runs["all"], runs["final"]
    assert [h[1:] for h in a.history] == [h[1:] for h in f.history]      # the same run
    assert f.info["vectors"] == f.info["policy_vectors"] == f.policy.num_vectors
    assert a.policy.num_vectors == a.info["policy_vectors"] > a.info["vectors"]
    # the last sweep's vectors are among the archive's
    arch = {row.tobytes() for row in np.asarray(a.policy.alphas) + 0.0}
    assert all(row.tobytes() in arch for row in np.asarray(f.policy.alphas) + 0.0)
    assert a.value >= a.lower - 1e-5 * abs(a.lower)        # float32 against float64
    with pytest.raises(ValueError, match="policy_vectors"):
        pbvi(m, 1.0, policy_vectors="some")


def test_support_buffer_is_top_k_of_the_buffer_as_rows_are_added():
    """The sweep's cached top_k equals a fresh top_k of the whole buffer, after
    rows are written in place and when the support size changes."""

    rng = np.random.default_rng(0)

    def rows(n):
        x = np.zeros((n, 64), np.float32)
        for r in x:
            r[rng.choice(64, 6, replace=False)] = rng.random(6) + 0.1
        return x

    buf = jnp.asarray(rows(128))
    sup = buffers.support_buffer(None, buf, 0, 50, 8)
    np.testing.assert_array_equal(np.asarray(sup[1]), np.asarray(jax.lax.top_k(buf, 8)[1]))
    buf = buffers.put_beliefs(buf, jnp.arange(50, 70), jnp.asarray(rows(20)), jnp.arange(20))
    sup = buffers.support_buffer(sup, buf, 50, 70, 8)
    want_v, want_i = jax.lax.top_k(buf, 8)
    np.testing.assert_array_equal(np.asarray(sup[0]), np.asarray(want_v))
    np.testing.assert_array_equal(np.asarray(sup[1]), np.asarray(want_i))
    assert buffers.support_buffer(sup, buf, 70, 70, 8) is sup
    wide = buffers.support_buffer(sup, buf, 70, 70, 16)
    np.testing.assert_array_equal(np.asarray(wide[1]), np.asarray(jax.lax.top_k(buf, 16)[1]))
    assert buffers.support_buffer(sup, buf, 70, 70, None) is None


def test_support_buffer_broadcasts_the_top_k_of_copied_rows():
    """With ``copies_after`` (the belief buffer's padding: copies of ``b0``), the
    first top_k of a buffer computes its leading rows only and still equals a
    fresh top_k of the whole buffer; the belief buffer is that layout."""

    rng = np.random.default_rng(1)
    S = 64
    b0 = np.zeros(S, np.float32)
    b0[rng.choice(S, 6, replace=False)] = rng.dirichlet(np.ones(6))
    beliefs = []
    for _ in range(70):
        r = np.zeros(S, np.float32)
        r[rng.choice(S, 5, replace=False)] = rng.dirichlet(np.ones(5))
        beliefs.append(r)
    src = jnp.asarray(np.stack(beliefs) * 2.0)          # normalised as they are written
    pending = [(src, np.arange(0, 70, 2)), (src, np.arange(1, 70, 2))]
    buf, n = buffers.belief_buffer(None, 0, pending, b0, 256)
    order = np.concatenate([np.arange(0, 70, 2), np.arange(1, 70, 2)])
    want = np.concatenate([b0[None], np.stack(beliefs)[order], np.repeat(b0[None], 256 - 71, 0)])
    np.testing.assert_allclose(np.asarray(buf), want, rtol=1e-6)
    assert n == 71 and pending == []
    sup = buffers.support_buffer(None, buf, 0, n, 8, copies_after=True)
    v, i = jax.lax.top_k(buf, 8)
    np.testing.assert_array_equal(np.asarray(sup[0]), np.asarray(v))
    np.testing.assert_array_equal(np.asarray(sup[1]), np.asarray(i))


def test_predecessor_lists_predict_as_the_successor_lists_do():
    """The gather over predecessor lists gives the scatter's predictions and
    supports (repeated successors merged); a state with more predecessors than
    the cap keeps the successor lists."""
    from pomdpjax.models import sparse_tabular_pomdp

    rng = np.random.default_rng(3)
    S, A, K, O = 40, 3, 4, 2
    ns = rng.integers(0, S, (A, S, K))
    ns[0, :, 1] = ns[0, :, 0]                       # a repeated successor
    pr = rng.dirichlet(np.ones(K), size=(A, S))
    pr[1, :, 3] = 0.0                               # padding-like zero entries
    pr[1] /= pr[1].sum(-1, keepdims=True)
    Om = rng.dirichlet(np.ones(O), size=(A, S))
    m = sparse_tabular_pomdp(ns, pr, Om, rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.95)
    mp = structure.with_predecessor_lists(m, max_in=64)
    assert isinstance(mp, structure.Predecessors)
    B = np.zeros((24, S), np.float32)
    for r in B:
        r[rng.choice(S, 5, replace=False)] = rng.dirichlet(np.ones(5))
    B = jnp.asarray(B)
    for a in range(A):
        np.testing.assert_allclose(np.asarray(kernels.predict_all(mp, B, a)),
                                   np.asarray(kernels.predict_all(m, B, a)), atol=1e-6)
        np.testing.assert_allclose(np.asarray(mp.predict(B[0], a)),
                                   np.asarray(m.predict(B[0], a)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(expansion.widths_and_keys(mp, B)[0]),
                                  np.asarray(expansion.widths_and_keys(m, B)[0]))
    assert structure.with_predecessor_lists(m, max_in=1) is m
