"""PO-UCT and the shared search tree, checked against exact enumeration on Tiger."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs import Histogram
from pomdpjax.envs.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT, make_tiger
from pomdpjax.models import BlackboxPOMDP
from pomdpjax.solvers.pouct import pouct, pouct_plan_for_time
from pomdpjax.solvers.tree import TreeSearchConfig, preferred_actions_prior

GAMMA = 0.95


# ----- independent truth: Tiger's finite-horizon Q-values by enumeration ---------
# Written from the problem's rules (not from the model code): listening keeps the
# state and hears the right side w.p. 0.85; opening resets the tiger uniformly and
# hears a fair coin; rewards -1 / +10 / -100.
T_ = np.array([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
O_ = np.array([[[0.85, 0.15], [0.15, 0.85]], np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
R_ = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]])


def exact_q(b, horizon, tail="max"):
    """Q_H(b, a) for the 3 actions. ``tail='max'``: optimal continuation;
    ``tail='uniform'``: the continuation picks actions uniformly at random."""
    b = np.asarray(b, float)
    if horizon == 0:
        return np.zeros(3)
    q = np.zeros(3)
    for a in range(3):
        q[a] = b @ R_[a]
        pred = b @ T_[a]
        for o in range(2):
            po = pred @ O_[a][:, o]
            if po > 0:
                nxt = exact_q(pred * O_[a][:, o] / po, horizon - 1, tail)
                q[a] += GAMMA * po * (nxt.max() if tail == "max" else nxt.mean())
    return q


@pytest.fixture(scope="module")
def tiger():
    return make_tiger()


@functools.lru_cache(maxsize=None)
def batched_plan(num_sims, max_depth, c, **kw):
    """jit(vmap(plan)) over keys for one belief (cached: one compile per config)."""
    model = make_tiger()
    planner = pouct(num_sims=num_sims, max_depth=max_depth, exploration_const=c, **kw)

    @jax.jit
    def run(keys, belief):
        a, _, info = jax.vmap(lambda k: planner.plan(k, model, belief, ()))(keys)
        return a, info["q_values"], info["visit_counts"], info["tree_full"], info["num_sims"]

    return run


def keys(n, seed=0):
    return jax.random.split(jax.random.key(seed), n)


def test_enumeration_sanity():
    # Hand values: at horizon 1 the Q-values are the expected immediate rewards.
    np.testing.assert_allclose(exact_q([0.5, 0.5], 1), [-1, -45, -45])
    np.testing.assert_allclose(exact_q([0.97, 0.03], 1), [-1, -96.7, 6.7])
    # Horizon 2 from uniform: listen, then (posterior .85/.15) listen again is best.
    np.testing.assert_allclose(exact_q([0.5, 0.5], 2)[0], -1 - 0.95)


def test_q_values_converge_to_enumeration_round_robin():
    """With a huge exploration constant UCB1 visits every action of every node
    evenly, so the root Q-values converge to the exact Q of "take a, then act
    uniformly at random", for every action (each gets a third of the visits)."""
    run = batched_plan(6000, 2, 1e5)
    for probs in ([0.5, 0.5], [0.97, 0.03]):
        want = exact_q(probs, 2, tail="uniform")
        errs = []
        for sims_keys in (keys(4, 1),):
            _, q, n, full, ns = run(sims_keys, Histogram.create(probs))
            assert not bool(np.any(full)) and np.all(np.asarray(ns) == 6000)
            errs.append(np.abs(np.asarray(q).mean(0) - want))
        # 2000 visits per action, returns' s.d. < 80: s.e. of a 4-tree mean < 1.
        assert np.all(errs[-1] < 3.0), (probs, np.asarray(q).mean(0), want)


@pytest.mark.parametrize("horizon,c,tol", [
    (2, 30.0, 0.5), pytest.param(3, 100.0, 2.0, marks=pytest.mark.slow)])
def test_greedy_q_converges_to_exact_optimal_q(horizon, c, tol):
    """The most visited root action's Q converges to the exact optimal Q_H, and
    the error shrinks as simulations grow. (Suboptimal actions get O(log N) visits
    under UCB1, so their running means converge far more slowly; see
    docs/tree_search.md.)"""
    want = exact_q([0.5, 0.5], horizon)
    errs = []
    for sims in (500, 20000):
        a, q, n, _, _ = batched_plan(sims, horizon, c)(keys(8, 2), Histogram.create([0.5, 0.5]))
        a, q = np.asarray(a), np.asarray(q)
        assert np.all(a == LISTEN)
        errs.append(abs(q[:, LISTEN].mean() - want[LISTEN]))
    assert errs[1] < errs[0]
    assert errs[1] < tol, (errs, want)


def test_uniform_belief_listens(tiger):
    run = batched_plan(500, 3, 100.0)
    a, q, _, _, _ = run(keys(8, 3), Histogram.from_model(tiger))
    assert np.all(np.asarray(a) == LISTEN)
    assert exact_q([0.5, 0.5], 3).argmax() == LISTEN


def test_confident_belief_opens_the_other_door():
    # Horizon 1 (exact optimum: open the door away from the tiger, by enumeration).
    run = batched_plan(2000, 1, 100.0)
    assert exact_q([0.97, 0.03], 1).argmax() == OPEN_RIGHT
    a, q, _, _, _ = run(keys(8, 4), Histogram.create([0.97, 0.03]))
    assert np.all(np.asarray(a) == OPEN_RIGHT)
    np.testing.assert_allclose(np.asarray(q)[:, LISTEN], -1.0, atol=1e-5)   # deterministic reward
    a, _, _, _, _ = run(keys(8, 5), Histogram.create([0.03, 0.97]))
    assert np.all(np.asarray(a) == OPEN_LEFT)


# ----- determinism, vmap, settings -----------------------------------------------
@pytest.fixture(scope="module")
def small_plan():
    model = make_tiger()
    planner = pouct(num_sims=64, max_depth=6, exploration_const=50.0)
    return model, planner, jax.jit(lambda k, b: planner.plan(k, model, b, ()))


def test_same_key_same_tree_and_action(small_plan):
    model, planner, plan = small_plan
    b = Histogram.from_model(model)
    a1, _, i1 = plan(jax.random.key(7), b)
    a2, _, i2 = plan(jax.random.key(7), b)
    chex_equal = jax.tree_util.tree_map(lambda x, y: bool(np.array_equal(x, y)), i1["tree"], i2["tree"])
    assert all(jax.tree_util.tree_leaves(chex_equal)) and int(a1) == int(a2)
    _, _, i3 = plan(jax.random.key(8), b)
    assert not np.array_equal(i1["tree"].q_values, i3["tree"].q_values)
    # raw uint32[2] keys work too
    a4, _, _ = plan(jax.random.PRNGKey(7), b)
    assert a4.dtype == jnp.int32


def test_vmap_over_beliefs_and_keys_equals_loop(small_plan):
    model, planner, plan = small_plan
    probs = jnp.asarray([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]], jnp.float32)
    beliefs = jax.vmap(lambda p: Histogram(p, jnp.arange(2, dtype=jnp.int32), jnp.zeros(())))(probs)
    ks = keys(3, 9)
    a_b, _, i_b = jax.jit(jax.vmap(lambda k, b: planner.plan(k, model, b, ())))(ks, beliefs)
    # rows sliced on the host (eager slices compile one by one)
    a_b, i_b = np.asarray(a_b), jax.tree_util.tree_map(np.asarray, i_b)
    for i in range(3):
        b = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[i]), beliefs)
        a, _, info = plan(ks[i], b)
        assert int(a) == int(a_b[i])
        np.testing.assert_array_equal(info["visit_counts"], i_b["visit_counts"][i])
        np.testing.assert_allclose(info["q_values"], i_b["q_values"][i], rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(jax.tree_util.tree_map(np.asarray, info["tree"]).children,
                                      i_b["tree"].children[i])


def test_info_contract(small_plan):
    model, planner, plan = small_plan
    a, state, info = plan(jax.random.key(0), Histogram.from_model(model))
    assert state == ()
    assert info["num_sims"].dtype == jnp.int32 and int(info["num_sims"]) == 64
    assert info["tree_full"].dtype == jnp.bool_ and not bool(info["tree_full"])
    assert info["visit_counts"].shape == (3,) and info["q_values"].shape == (3,)
    # every simulation visits the root once
    assert int(info["visit_counts"].sum()) == 64 == int(info["tree"].node_visits[0])
    assert 1 < int(info["num_nodes"]) <= 65


@pytest.mark.parametrize("kw,match", [
    (dict(num_sims=0), "num_sims"), (dict(num_sims=-3), "num_sims"),
    (dict(max_depth=0), "max_depth"), (dict(num_sims=1.5), "num_sims"),
    (dict(exploration_const=float("nan")), "exploration_const"),
    (dict(discount=1.5), "discount"), (dict(max_obs=0), "max_obs"),
])
def test_bad_settings_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        pouct(**kw)


def test_model_without_obs_key_raises():
    def step(params, key, s, a):
        return s + 1.0, jnp.array([0.5, 0.5]), 0.0, False

    model = BlackboxPOMDP(params=(), init_fn=lambda p, k: jnp.zeros(()), step_fn=step,
                          num_actions=2, discount=0.9)
    planner = pouct(num_sims=4, max_depth=2)
    belief = pj.Particles.from_states(jnp.zeros((3,)))
    with pytest.raises(ValueError, match="obs_key"):
        planner.plan(jax.random.key(0), model, belief, ())
    with pytest.raises(TypeError, match="sample"):
        planner.plan(jax.random.key(0), make_tiger(), object(), ())


def test_full_tree_is_flagged():
    model = make_tiger()
    b = Histogram.from_model(model)
    # node capacity below the simulations
    p = pouct(num_sims=50, max_depth=5, exploration_const=50.0, max_nodes=4)
    _, _, info = jax.jit(lambda k: p.plan(k, model, b, ()))(jax.random.key(0))
    assert bool(info["tree_full"]) and int(info["node_overflow"]) > 0
    assert int(info["num_nodes"]) == 4 and int(info["num_sims"]) == 50
    # observation table narrower than the observations
    p = pouct(num_sims=50, max_depth=5, exploration_const=50.0, max_obs=1)
    _, _, info = jax.jit(lambda k: p.plan(k, model, b, ()))(jax.random.key(0))
    assert bool(info["tree_full"]) and int(info["obs_overflow"]) > 0
    assert int(info["node_overflow"]) == 0


def _chain_model():
    """State 0; action 0 → terminal state 1 with reward 1; action 1 → stays at 0,
    reward 0. From the terminal state any step would pay 100 (never taken if
    terminal states end simulations)."""

    def step(params, key, s, a):
        s2 = jnp.where(s == 1, 1, jnp.where(a == 0, 1, 0)).astype(jnp.int32)
        r = jnp.where(s == 1, 100.0, jnp.where(a == 0, 1.0, 0.0))
        return s2, s2, r, s2 == 1

    return BlackboxPOMDP(params=(), init_fn=lambda p, k: jnp.zeros((), jnp.int32), step_fn=step,
                         num_actions=2, discount=0.9, obs_key_fn=lambda p, o: o.astype(jnp.int32))


def test_terminal_states_end_simulations_and_rollouts():
    model = _chain_model()
    belief = pj.Particles.from_states(jnp.zeros((4,), jnp.int32))
    p = pouct(num_sims=200, max_depth=6, exploration_const=1.0)
    a, _, info = jax.jit(lambda k: p.plan(k, model, belief, ()))(jax.random.key(0))
    # Q(0) = 1 exactly; Q(1) = 0.9 * (value at 0) <= 0.9 < 1 (no 100s leak in).
    np.testing.assert_allclose(info["q_values"][0], 1.0, atol=1e-6)
    assert float(info["q_values"][1]) <= 0.9 + 1e-5
    assert int(a) == 0


def test_rollout_policy_and_action_prior():
    model = _chain_model()
    belief = pj.Particles.from_states(jnp.zeros((4,), jnp.int32))
    # Rollout always takes action 1 (never ends): Q(1) from a 1-step tree is 0.
    prior = preferred_actions_prior(lambda s: jnp.array([False, True]), num_visits=10, value=5.0)
    p = pouct(num_sims=3, max_depth=1, exploration_const=0.0, action_prior=prior,
              rollout_policy=lambda k, s: jnp.int32(1))
    _, _, info = jax.jit(lambda k: p.plan(k, model, belief, ()))(jax.random.key(0))
    # unvisited action 0 is tried first, then the prior-preferred action 1 with
    # (n=10, Q=5) is greedy: two real visits of reward 0 pull Q to 5*10/12.
    np.testing.assert_array_equal(info["visit_counts"], [1, 12])
    np.testing.assert_allclose(info["q_values"], [1.0, 50.0 / 12.0], rtol=1e-5)
    # arrays as a prior (every node) and num_visits_init / value_init
    p = pouct(num_sims=1, max_depth=1, exploration_const=0.0, num_visits_init=2, value_init=3.0)
    _, _, info = jax.jit(lambda k: p.plan(k, model, belief, ()))(jax.random.key(0))
    assert sorted(np.asarray(info["visit_counts"]).tolist()) == [2, 3]
    # the user rollout policy finishes the horizon: a1 (reward 0) opens a leaf,
    # the rollout takes action 0 (reward 1, terminal): return 0 + 0.9 * 1.
    p = pouct(num_sims=1, max_depth=3, exploration_const=0.0,
              action_prior=(jnp.array([1, 1]), jnp.array([-1.0, 0.0])),
              rollout_policy=lambda k, s: jnp.int32(0))
    _, _, info = jax.jit(lambda k: p.plan(k, model, belief, ()))(jax.random.key(0))
    np.testing.assert_allclose(info["q_values"], [-1.0, 0.45], rtol=1e-6)


def test_time_budget_reports_sims_and_matches_count_budget():
    model = make_tiger()
    b = Histogram.from_model(model)
    kw = dict(max_depth=4, exploration_const=50.0)
    a, info = pouct_plan_for_time(jax.random.key(3), model, b, time_limit_s=0.05,
                                  chunk_sims=32, max_sims=256, **kw)
    n = int(info["num_sims"])
    assert n % 32 == 0 and 32 <= n <= 256 and info["elapsed_s"] > 0
    # chunking does not change the tree: same key and count as one plan() call
    p = pouct(num_sims=n, max_nodes=257, **kw)
    a2, _, info2 = jax.jit(lambda k: p.plan(k, model, b, ()))(jax.random.key(3))
    np.testing.assert_array_equal(info["tree"].action_visits, info2["tree"].action_visits)
    np.testing.assert_allclose(info["tree"].q_values, info2["tree"].q_values, rtol=1e-5, atol=1e-4)
    assert int(a) == int(a2)
    with pytest.raises(ValueError, match="time_limit_s"):
        pouct_plan_for_time(jax.random.key(3), model, b, time_limit_s=0.0, **kw)


def test_registry_and_runner_record_num_sims_and_tree_full():
    model = make_tiger()
    planner = pj.make_solver("pouct", model, {"num_sims": 16, "max_depth": 3, "exploration_const": None,
                                              "max_obs": None})
    ep = jax.jit(lambda k: pj.run_episode(k, model, model, Histogram.from_model(model), planner, 4))(
        jax.random.key(0))
    assert set(["num_sims", "tree_full"]) <= set(ep.info)
    np.testing.assert_array_equal(ep.info["num_sims"][ep.active], 16.0)
    assert not np.any(np.asarray(ep.info["tree_full"]))
    with pytest.raises(ValueError, match="num_sims"):
        pj.make_solver("pouct", model, {"num_sims": 0})


def test_uniform_legal_action_is_uniform_over_legal():
    from pomdpjax.solvers.tree import uniform_legal_action

    mask = jnp.array([False, True, True, False, True])
    draws = np.asarray(jax.jit(jax.vmap(lambda k: uniform_legal_action(k, mask)))(keys(6000, 11)))
    counts = np.bincount(draws, minlength=5)
    assert counts[0] == counts[3] == 0
    np.testing.assert_allclose(counts[[1, 2, 4]] / 6000, 1 / 3, atol=0.03)
    one = jnp.array([False, False, True])
    assert np.all(np.asarray(jax.jit(jax.vmap(lambda k: uniform_legal_action(k, one)))(keys(50))) == 2)


_DEPTHS = (1, 2, 3, 4, 7, 8, 10, 30, 31, 32, 33, 100)
_GAMMAS = (0.95, 0.5, 1.0)


def _rewards(depth):
    return np.random.default_rng(depth).normal(size=depth + 1).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _all_returns_to_go():
    """``_returns_to_go`` of every (depth, gamma) case below, from one compiled
    program (eager calls compile op by op, for every depth)."""
    from pomdpjax.solvers.tree import _returns_to_go

    run = jax.jit(lambda rs: [[_returns_to_go(r, g) for g in _GAMMAS] for r in rs])
    out = run([jnp.asarray(_rewards(d)) for d in _DEPTHS])
    return {(d, g): np.asarray(out[i][j]) for i, d in enumerate(_DEPTHS) for j, g in enumerate(_GAMMAS)}


@pytest.mark.parametrize("depth", _DEPTHS)
@pytest.mark.parametrize("gamma", _GAMMAS)
def test_returns_to_go_equals_the_recurrence(depth, gamma):
    r = _rewards(depth)
    want, g = np.zeros(depth), float(r[depth])
    for t in range(depth - 1, -1, -1):      # G_t = r_t + gamma G_(t+1), float64
        g = float(r[t]) + gamma * g
        want[t] = g
    got = _all_returns_to_go()[(depth, gamma)]
    assert got.shape == (depth,)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


# ----- subtree reuse ----------------------------------------------------------------
def _subtree(tree, node):
    """Nested dict of one node's statistics and its children keyed by
    (action, observation key), read by walking ``children`` in Python."""
    t = jax.tree_util.tree_map(np.asarray, tree)
    kids = {}
    for a in range(t.children.shape[1]):
        for k in range(t.children.shape[2]):
            c = int(t.children[node, a, k])
            if c >= 0:
                kids[(a, int(t.obs_keys[node, a, k]))] = _subtree(tree, c)
    return {"visits": int(t.node_visits[node]), "n": t.action_visits[node].tolist(),
            "q": t.q_values[node].tolist(), "legal": t.legal[node].tolist(), "kids": kids}


def _count(sub):
    return 1 + sum(_count(k) for k in sub["kids"].values())


def test_reroot_keeps_exactly_the_subtree():
    """The re-rooted tree is the old child's subtree, node for node (checked by a
    Python walk of both), compacted to the front with parents before children."""
    from pomdpjax.solvers.tree import init_tree, reroot, run_simulations

    model = make_tiger()
    b = Histogram.from_model(model)
    cfg = TreeSearchConfig(num_sims=300, max_depth=6, exploration_const=50.0, reuse_tree=True)
    assert cfg.capacity == 601
    # one compiled program each for the search and the two re-rootings (eager
    # calls would compile op by op)
    search = jax.jit(lambda k0, k1: run_simulations(
        cfg, model, init_tree(cfg, model, b.sample(k0)), k1, b.sample, 0, cfg.num_sims))
    tree = search(jax.random.key(0), jax.random.key(1))
    reroot_all = jax.jit(reroot)
    reroot_few = jax.jit(functools.partial(reroot, max_keep=5))
    old = _subtree(tree, 0)
    for (a, o), sub in old["kids"].items():
        new, found = reroot_all(tree, a, o)
        assert bool(found)
        assert _subtree(new, 0) == sub
        m = int(new.num_nodes)
        assert m == _count(sub)
        assert int(new.num_sims) == 0 and int(new.node_overflow) == 0
        par = np.asarray(new.parent)
        assert par[0] == -1 and np.all(par[1:m] < np.arange(1, m)) and np.all(par[1:m] >= 0)
        assert np.all(np.asarray(new.children)[m:] == -1)
        d = np.asarray(new.node_depth)
        np.testing.assert_array_equal(d[1:m], d[par[1:m]] + 1)
        # at most max_keep nodes: an index-order prefix, still a consistent tree
        small, _ = reroot_few(tree, a, o)
        k = int(small.num_nodes)
        assert k == min(5, m)
        ch = np.asarray(small.children)
        assert np.all(ch[:k] < k) and np.all(ch[k:] == -1)
        np.testing.assert_array_equal(np.asarray(small.node_visits)[:k], np.asarray(new.node_visits)[:k])
    _, found = reroot_all(tree, OPEN_LEFT, 7)      # an observation key never seen
    assert not bool(found)


@pytest.mark.slow
def test_reuse_tree_plans_on_the_kept_subtree():
    """With reuse_tree, the next plan starts from the kept subtree (its root visits
    are the child's plus this step's simulations), episodes are deterministic, and
    after an unseen observation a fresh tree is searched."""
    model = make_tiger()
    b0 = Histogram.from_model(model)
    planner = pouct(num_sims=200, max_depth=6, exploration_const=50.0, reuse_tree=True)
    st = planner.init(jax.random.key(0), model, b0)
    assert not bool(st.valid)
    plan = jax.jit(planner.plan)         # one program for both searches
    a, st, info = plan(jax.random.key(1), model, b0, st)
    assert int(info["num_sims"]) == 200
    tree = info["tree"]
    o = 0
    kid = _subtree(tree, 0)["kids"][(int(a), o)]
    b1, st1 = jax.jit(planner.update)(jax.random.key(2), model, b0, st, a, jnp.int32(o))
    assert bool(st1.valid) and int(st1.tree.node_visits[0]) == kid["visits"]
    _, _, info1 = plan(jax.random.key(3), model, b1, st1)
    assert int(info1["tree"].node_visits[0]) == kid["visits"] + 200
    assert int(info1["num_sims"]) == 200
    # same key, same episode; the runner carries the kept tree
    run = jax.jit(lambda k: pj.run_episode(k, model, model, b0, planner, 5))
    e1, e2 = run(jax.random.key(4)), run(jax.random.key(4))
    np.testing.assert_array_equal(np.asarray(e1.actions), np.asarray(e2.actions))
    np.testing.assert_array_equal(np.asarray(e1.rewards), np.asarray(e2.rewards))


# ----- the seams of simulate: selection rule, leaf evaluation -----------------------
def _uniform_value(horizon):
    """V_h(s) of the uniform random policy on Tiger, h = 0..horizon (float64[h+1, 2]),
    by enumeration from the rules (a state-based value: the policy ignores the
    belief)."""
    v = [np.zeros(2)]
    for _ in range(horizon):
        v.append(np.mean([R_[a] + GAMMA * T_[a] @ v[-1] for a in range(3)], axis=0))
    return np.asarray(v)


def test_exact_leaf_value_gives_the_enumerated_root_q_at_depth_one():
    """A tree of one node (every observation is a leaf at depth 1) whose leaves are
    valued by the exact uniform-policy value V_(H-1)(s') gives root Q-values equal
    to the enumerated Q of "take a, then act uniformly" (horizon H = 3): from a
    known state every return is deterministic, so equality holds to rounding."""
    from pomdpjax.solvers.pouct import pouct_from_config
    from pomdpjax.solvers.tree import value_leaf

    v = jnp.asarray(_uniform_value(3), jnp.float32)
    leaf = value_leaf(lambda s, steps: v[steps, s])
    cfg = TreeSearchConfig(num_sims=30, max_depth=3, exploration_const=1e5, max_nodes=1)
    planner = pouct_from_config(cfg, leaf=leaf)
    plan = jax.jit(lambda k, b: planner.plan(k, make_tiger(), b, ()))    # one program, two beliefs
    for probs in ([1.0, 0.0], [0.0, 1.0]):
        _, _, info = plan(jax.random.key(0), Histogram.create(probs))
        np.testing.assert_array_equal(info["visit_counts"], [10, 10, 10])
        np.testing.assert_allclose(info["q_values"], exact_q(probs, 3, tail="uniform"),
                                   rtol=1e-5, atol=1e-4)
    # the default rollouts estimate the same values with noise (random actions)
    _, _, info = jax.jit(lambda k, b: pouct_from_config(cfg).plan(k, make_tiger(), b, ()))(
        jax.random.key(0), Histogram.create([1.0, 0.0]))
    assert np.abs(np.asarray(info["q_values"]) - exact_q([1.0, 0.0], 3, "uniform")).max() > 1.0


def test_custom_selection_rule_and_leaf_value_steer_the_search():
    """A rule that always listens puts every visit on listen at every node; a
    constant leaf value L enters Q(listen) exactly where a new node is made (one
    per observation at depth 1, then depth 2 ends the horizon):
    Q = (2 (-1 + g L) + (N - 2)(-1 - g)) / N."""
    from pomdpjax.solvers.pouct import pouct_from_config
    from pomdpjax.solvers.tree import value_leaf

    n, big = 50, 10.0
    cfg = TreeSearchConfig(num_sims=n, max_depth=2, exploration_const=1.0)
    listen = lambda u, row, depth: jnp.int32(LISTEN)
    planner = pouct_from_config(cfg, select=listen, leaf=value_leaf(lambda s, steps: big * steps))
    _, _, info = jax.jit(lambda k: planner.plan(k, make_tiger(), Histogram.create([0.5, 0.5]), ()))(
        jax.random.key(1))
    t = info["tree"]
    assert int(info["num_nodes"]) == 3                  # the root and one node per growl
    np.testing.assert_array_equal(info["visit_counts"], [n, 0, 0])
    np.testing.assert_array_equal(np.asarray(t.action_visits[1:3, 1:]), 0)
    want = (2 * (-1 + GAMMA * big) + (n - 2) * (-1 - GAMMA)) / n
    np.testing.assert_allclose(float(info["q_values"][LISTEN]), want, rtol=1e-6)
    # a rule by depth: open the right door below the root
    by_depth = lambda u, row, depth: jnp.where(depth == 0, LISTEN, OPEN_RIGHT).astype(jnp.int32)
    planner = pouct_from_config(cfg, select=by_depth)
    _, _, info = jax.jit(lambda k: planner.plan(k, make_tiger(), Histogram.create([0.5, 0.5]), ()))(
        jax.random.key(1))
    av = np.asarray(info["tree"].action_visits[1:3])
    assert av[:, OPEN_RIGHT].sum() == n - 2 and av[:, [LISTEN, OPEN_LEFT]].sum() == 0


# ----- planning by time, compiled once ------------------------------------------------
def test_timed_planner_compiles_once_per_structure():
    """The second and later calls of a time-budget planner reuse its compiled
    kernels (one entry per model/belief structure); its tree equals the count
    budget planner's for the same key and number of simulations."""
    from pomdpjax.solvers.pouct import pouct_for_time

    model = make_tiger()
    planner = pouct_for_time(1e-6, chunk_sims=16, max_sims=64, max_depth=4,
                             exploration_const=50.0)
    st = planner.init(jax.random.key(0), model, Histogram.from_model(model))
    outs = []
    for probs in ([0.5, 0.5], [0.8, 0.2], [0.5, 0.5]):
        # a call's tree is valid until the next call (its buffer is reused)
        a, s, info = planner.plan(jax.random.key(3), model, Histogram.create(probs), st)
        assert int(info["num_sims"]) == 16 and s == () and info["elapsed_s"] > 0
        outs.append((a, jax.tree_util.tree_map(np.asarray, info["tree"])))
    assert len(planner.search._kernels) == 1
    np.testing.assert_array_equal(outs[0][1].stats, outs[2][1].stats)
    np.testing.assert_array_equal(outs[0][1].branches, outs[2][1].branches)
    p = pouct(num_sims=16, max_nodes=65, max_depth=4, exploration_const=50.0)
    _, _, ref = jax.jit(lambda k: p.plan(k, model, Histogram.create([0.8, 0.2]), ()))(
        jax.random.key(3))
    for f in ("stats", "branches", "links", "num_nodes"):
        np.testing.assert_array_equal(getattr(outs[1][1], f), np.asarray(getattr(ref["tree"], f)))
    b, _ = planner.update(jax.random.key(4), model, Histogram.from_model(model), st,
                          jnp.int32(LISTEN), jnp.int32(0))
    assert float(b.probs[0]) > 0.8
    # reset_tree over a searched tree equals a fresh init_tree
    from pomdpjax.solvers.tree import init_tree, reset_tree

    s0 = jnp.int32(1)
    fresh = init_tree(planner.search.cfg, model, s0)
    again = jax.jit(lambda t: reset_tree(planner.search.cfg, model, t, s0))(ref["tree"])
    for x, y in zip(jax.tree_util.tree_leaves(fresh), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # another belief structure compiles its own kernels
    planner.plan(jax.random.key(3), model, pj.Particles.from_model(jax.random.key(0), model, 8), st)
    assert len(planner.search._kernels) == 2
    with pytest.raises(ValueError, match="time_limit_s"):
        pouct_for_time(0.0, max_depth=4)
    with pytest.raises(ValueError, match="reuse_tree"):
        pouct_for_time(0.1, max_depth=4, reuse_tree=True)
