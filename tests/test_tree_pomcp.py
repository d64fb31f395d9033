"""POMCP (reservoir beliefs), PO-rollout and the tree debugger."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs import Histogram, Particles
from pomdpjax.envs.tiger import ACTIONS, LISTEN, OBSERVATIONS, OPEN_LEFT, OPEN_RIGHT, make_tiger
from pomdpjax.models import BlackboxPOMDP
from pomdpjax.solvers.debug import TreeDebugger
from pomdpjax.solvers.pomcp import PomcpState, pomcp, reservoir_belief
from pomdpjax.solvers.porollout import porollout


@pytest.fixture(scope="module")
def tiger():
    return make_tiger()


@pytest.fixture(scope="module")
def searched(tiger):
    """One POMCP search from a uniform particle belief (N = 200)."""
    planner = pomcp(num_sims=1500, max_depth=3, exploration_const=100.0)
    belief = Particles.from_model(jax.random.key(1), tiger, 200)
    state0 = planner.init(jax.random.key(0), tiger, belief)
    plan = jax.jit(lambda k, b, s: planner.plan(k, tiger, b, s))
    a, state, info = plan(jax.random.key(2), belief, state0)
    update = jax.jit(lambda k, b, s, a, o: planner.update(k, tiger, b, s, a, o))
    return planner, belief, state0, a, state, info, plan, update


def test_pomcp_plans_listen_and_keeps_state_shapes(searched):
    planner, belief, state0, a, state, info, _, _ = searched
    assert int(a) == LISTEN
    assert jax.tree_util.tree_structure(state0) == jax.tree_util.tree_structure(state)
    for x, y in zip(jax.tree_util.tree_leaves(state0), jax.tree_util.tree_leaves(state)):
        assert x.shape == y.shape and x.dtype == y.dtype
    assert int(info["num_sims"]) == 1500 and not bool(info["tree_full"])
    # every simulation offers its depth-one state to one reservoir
    assert int(state.count.sum()) == 1500


def test_reservoir_states_match_their_observation(searched, tiger):
    """The listen/growl-left reservoir holds posterior samples: from a uniform
    prior, P(tiger-left | growl-left) = 0.85 (Bayes by hand)."""
    _, belief, _, _, state, _, _, update = searched
    nb, _ = update(jax.random.key(3), belief, state, jnp.int32(LISTEN), jnp.int32(0))
    assert int(nb.num_invented) == 0        # > 200 simulations reached that node
    frac_left = float(np.mean(np.asarray(nb.states) == 0))
    assert abs(frac_left - 0.85) < 0.08, frac_left
    nb, _ = update(jax.random.key(3), belief, state, jnp.int32(LISTEN), jnp.int32(1))
    assert abs(float(np.mean(np.asarray(nb.states) == 1)) - 0.85) < 0.08


def test_few_states_are_topped_up_and_counted(tiger):
    planner = pomcp(num_sims=12, max_depth=2, exploration_const=100.0)
    belief = Particles.from_model(jax.random.key(1), tiger, 50)
    s0 = planner.init(jax.random.key(0), tiger, belief)
    a, st, info = jax.jit(lambda k: planner.plan(k, tiger, belief, s0))(jax.random.key(5))
    counts = np.asarray(st.count)
    act, slot = np.unravel_index(np.argmax(counts), counts.shape)
    okey = int(st.obs_keys[act, slot])
    m = int(counts[act, slot])
    assert 0 < m < 50
    nb = jax.jit(lambda k, s, a, o: reservoir_belief(k, tiger, belief, s, a, o))(
        jax.random.key(6), st, jnp.int32(act), jnp.int32(okey))
    assert int(nb.num_invented) == 50 - m
    kept = np.asarray(st.reservoir[act, slot, :m])
    np.testing.assert_array_equal(np.asarray(nb.states)[:m], kept)
    # invented slots are copies of kept states (no reinvigoration function given)
    assert set(np.asarray(nb.states)[m:].tolist()) <= set(kept.tolist())


def test_unseen_observation_falls_back_to_rejection(tiger):
    """With one observation slot per action only the first growl seen under
    listen has a node; the other one falls back to Particles.update."""
    planner = pomcp(num_sims=30, max_depth=2, exploration_const=100.0, max_obs=1)
    belief = Particles.from_model(jax.random.key(1), tiger, 64)
    s0 = planner.init(jax.random.key(0), tiger, belief)
    _, st, info = jax.jit(lambda k: planner.plan(k, tiger, belief, s0))(jax.random.key(5))
    assert bool(info["tree_full"])              # the table overflowed, and says so
    seen = int(st.obs_keys[LISTEN, 0])
    unseen = 1 - seen
    key = jax.random.key(9)
    nb = jax.jit(lambda k, s, o: reservoir_belief(k, tiger, belief, s, jnp.int32(LISTEN), o))(
        key, st, jnp.int32(unseen))
    want = jax.jit(lambda k, o: belief.update(k, tiger, jnp.int32(LISTEN), o))(
        jax.random.split(key, 3)[2], jnp.int32(unseen))
    np.testing.assert_array_equal(nb.states, want.states)
    assert int(nb.num_invented) == int(want.num_invented)


def test_pomcp_bad_input(tiger):
    planner = pomcp(num_sims=8, max_depth=2)
    with pytest.raises(TypeError, match="Particles"):
        planner.init(jax.random.key(0), tiger, Histogram.from_model(tiger))
    with pytest.raises(TypeError, match="Particles"):
        planner.plan(jax.random.key(0), tiger, Histogram.from_model(tiger), ())

    def step(params, key, s, a):
        return s + 1.0, jnp.array([0.5, 0.5]), 0.0, False

    no_key = BlackboxPOMDP(params=(), init_fn=lambda p, k: jnp.zeros(()), step_fn=step,
                           num_actions=2, discount=0.9)
    belief = Particles.from_states(jnp.zeros((3,)))
    with pytest.raises(ValueError, match="obs_key"):
        planner.init(jax.random.key(0), no_key, belief)
    with pytest.raises(ValueError, match="num_sims"):
        pomcp(num_sims=0)
    with pytest.raises(ValueError, match="max_depth"):
        pomcp(max_depth=-1)


@pytest.mark.slow
def test_pomcp_episodes_run_through_the_runner(tiger):
    planner = pj.make_solver("pomcp", tiger, {"num_sims": 64, "max_depth": 3, "exploration_const": 100.0})
    res = pj.evaluate(jax.random.key(0), tiger, tiger,
                      lambda k: Particles.from_model(k, tiger, 64), planner, 4, 5)
    assert res.summary["episodes"] == 4
    np.testing.assert_array_equal(res.info["num_sims"], 64.0)


def test_pomcp_runs_on_vector_observation_keys(tiger):
    """A model whose ``obs_key`` is int32[2] (as an object-factored model's joint key):
    POMCP's state keeps the tree's [A, K, W] keys from ``init`` on, and its episodes
    equal those on the scalar-key model (the second key entry is constant)."""
    def step(params, key, state, action):
        out = tiger.step(key, state, action)
        return out.next_state, out.observation, out.reward, out.done

    vec = BlackboxPOMDP(None, lambda p, k: tiger.init_state(k), step, 3, tiger.discount,
                        obs_key_fn=lambda p, o: jnp.stack([jnp.asarray(o, jnp.int32), 7]))
    scalar = BlackboxPOMDP(None, lambda p, k: tiger.init_state(k), step, 3, tiger.discount,
                           obs_key_fn=lambda p, o: jnp.asarray(o, jnp.int32))
    runs = []
    for m in (vec, scalar):
        planner = pomcp(num_sims=32, max_depth=3, exploration_const=100.0)
        state = planner.init(jax.random.key(0), m, Particles.from_model(jax.random.key(1), m, 32))
        want = (3, state.used.shape[1]) + ((2,) if m is vec else ())
        assert state.obs_keys.shape == want
        run = jax.jit(lambda k, m=m, pl=planner: pj.run_episode(
            k, m, m, lambda kk: Particles.from_model(kk, m, 32), pl, 6))
        runs.append(run(jax.random.key(3)))
    np.testing.assert_array_equal(np.asarray(runs[0].actions), np.asarray(runs[1].actions))
    np.testing.assert_array_equal(np.asarray(runs[0].rewards), np.asarray(runs[1].rewards))


# ----- PO-rollout -----------------------------------------------------------------
def test_porollout_scores_each_action_by_its_own_rollouts(tiger):
    planner = porollout(num_sims=3000, max_depth=1)
    plan = jax.jit(lambda k, b: planner.plan(k, tiger, b, ()))
    a, _, info = plan(jax.random.key(0), Histogram.create([0.97, 0.03]))
    assert int(a) == OPEN_RIGHT
    np.testing.assert_array_equal(info["visit_counts"], [1000, 1000, 1000])
    assert int(info["num_sims"]) == 3000 and not bool(info["tree_full"])
    # horizon 1: Q = expected immediate reward (-1, -96.7, 6.7), by hand
    np.testing.assert_allclose(info["q_values"], [-1.0, -96.7, 6.7], atol=2.5)
    # independent rollouts: shared root states would make Q(open-left) +
    # Q(open-right) exactly -90 on every seed; independent ones hit it only when
    # both actions drew the same number of left tigers (about 2.5% per seed)
    sums = []
    for seed in range(1, 5):
        a, _, info = plan(jax.random.key(seed), Histogram.create([0.5, 0.5]))
        assert int(a) == LISTEN
        sums.append(float(info["q_values"][1] + info["q_values"][2]))
    assert max(abs(v + 90.0) for v in sums) > 1e-3, sums
    with pytest.raises(ValueError, match="num_sims"):
        porollout(num_sims=0)


# ----- debugger ---------------------------------------------------------------------
def test_tree_debugger(searched):
    _, _, _, a, _, info, _, _ = searched
    dbg = TreeDebugger(info["tree"], action_names=ACTIONS, obs_names=OBSERVATIONS)
    per_depth = dbg.nodes_per_depth()
    assert per_depth[0] == 1 and sum(per_depth) == dbg.num_nodes == int(info["num_nodes"])
    # depth one: one node per (action, observation) pair the root's table holds
    # (at most 3 x 2); max_depth 3: depths 0, 1, 2
    root_kids = int((np.asarray(info["tree"].children[0]) >= 0).sum())
    assert per_depth[1] == root_kids and 4 <= root_kids <= 6 and len(per_depth) == 3
    rows = dbg.table(0)
    assert [r["visits"] for r in rows] == np.asarray(info["visit_counts"]).tolist()
    seq = dbg.best_sequence()
    assert seq[0][0] == int(a) and len(seq) <= 3
    text = dbg.render(depth=2)
    assert "listen" in text and "growl-left" in text and "node 0" in text
    # the path back from any node retraces the children tables
    node = dbg.num_nodes - 1
    path = dbg.path_to(node)
    v = 0
    for act, okey in path:
        v = dict(dbg.children(v, act))[okey]
    assert v == node
    with pytest.raises(ValueError, match="index"):
        batched = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), info["tree"])
        TreeDebugger(batched)
    assert TreeDebugger(batched, index=1).num_nodes == dbg.num_nodes


def test_illegal_actions_get_no_prior_counts_and_are_never_chosen():
    """RockSample with legal-move filtering: at the start (west edge, no rock) WEST
    and SAMPLE are illegal; they get no initial counts and no visits."""
    from pomdpjax.envs.rocksample import SAMPLE, WEST

    rs = pj.make("rocksample-7-8", legal_moves_only=True)
    # the search of test_pomcp_results_equal_the_recorded_ones (the same settings,
    # belief and compiled function, which then loads this program from the cache)
    belief = Particles.from_model(jax.random.key(0), rs, 64)
    planner = pomcp(num_sims=200, max_depth=10, exploration_const=5.0, num_visits_init=1)
    s0 = planner.init(jax.random.key(100), rs, belief)
    plan = jax.jit(lambda k, b, s: planner.plan(k, rs, b, s))
    a, _, info = plan(jax.random.key(1), belief, s0)
    n = np.asarray(info["visit_counts"])
    assert n[WEST] == 0 and n[SAMPLE] == 0 and int(a) not in (WEST, SAMPLE)
    assert np.all(n[[i for i in range(rs.num_actions) if i not in (WEST, SAMPLE)]] >= 1)

    # the packed layout, read through the tree's properties: visits are conserved
    # (a node's action visits are its simulations plus one prior count per legal
    # action), illegal actions hold nothing, links agree with the branch tables,
    # and unused nodes are empty
    t = jax.tree_util.tree_map(np.asarray, info["tree"])
    m = int(t.num_nodes)
    legal, av, nv = t.legal[:m], t.action_visits[:m], t.node_visits[:m]
    np.testing.assert_array_equal(av.sum(1), nv + legal.sum(1))
    assert np.all(av[~legal] == 0) and np.all(t.q_values[:m][~legal] == 0)
    assert nv[0] == 200 and t.node_depth[0] == 0 and t.parent[0] == -1
    for node, act, k in zip(*np.nonzero(t.children[:m] >= 0)):
        c = t.children[node, act, k]
        assert (t.parent[c], t.parent_action[c], t.parent_obs[c], t.node_depth[c]) == (
            node, act, t.obs_keys[node, act, k], t.node_depth[node] + 1)
    assert not t.legal[m:].any() and np.all(t.children[m:] == -1) and np.all(t.parent[m:] == -1)


@pytest.mark.slow
def test_pomcp_reuse_tree_keeps_subtree_and_same_belief(tiger):
    """POMCP with reuse_tree: the first step's search and next belief equal the
    fresh-tree planner's (same key); the next search starts from the kept subtree."""
    # the reuse planner, belief and compiled functions of
    # test_pomcp_results_equal_the_recorded_ones (which then loads them from the cache)
    b0 = Particles.from_model(jax.random.key(1), tiger, 100)
    fresh = pomcp(num_sims=200, max_depth=4, exploration_const=50.0)
    reuse = pomcp(num_sims=200, max_depth=4, exploration_const=50.0, reuse_tree=True)
    out = []
    for p in (fresh, reuse):
        # compiled as _check_recorded compiles them (eager calls compile op by op);
        # the reuse planner's plan once for both of its searches
        plan = jax.jit(lambda k, b, s, p=p: p.plan(k, tiger, b, s))
        update = jax.jit(lambda k, b, s, a, o, p=p: p.update(k, tiger, b, s, a, o))
        st = p.init(jax.random.key(1), tiger, b0)
        a, st, info = plan(jax.random.key(2), b0, st)
        t = jax.tree_util.tree_map(np.asarray, info["tree"])
        kids = t.children[0, LISTEN]
        slot = int(np.argmax(kids >= 0))          # an observation the search saw
        o = int(t.obs_keys[0, LISTEN, slot])
        b1, st = update(jax.random.key(3), b0, st, jnp.int32(LISTEN), jnp.int32(o))
        out.append((a, info, b1, st, plan))
    (a_f, i_f, b_f, _, _), (a_r, i_r, b_r, st_r, plan_r) = out
    assert int(a_f) == int(a_r)
    np.testing.assert_array_equal(np.asarray(i_f["visit_counts"]), np.asarray(i_r["visit_counts"]))
    np.testing.assert_array_equal(np.asarray(b_f.states), np.asarray(b_r.states))
    t = jax.tree_util.tree_map(np.asarray, i_r["tree"])
    child = int(t.children[0, LISTEN][slot])
    assert bool(st_r.kept.valid)
    kept = jax.tree_util.tree_map(np.asarray, st_r.kept.tree)
    assert int(kept.node_visits[0]) == int(t.node_visits[child])
    _, _, info2 = plan_r(jax.random.key(4), b_r, st_r)
    t2 = jax.tree_util.tree_map(np.asarray, info2["tree"])
    assert int(t2.node_visits[0]) == int(t.node_visits[child]) + 200


# ----- the reservoirs as a per-step hook: results unchanged, key for key -----------
def _checksum(tree):
    """One int per leaf: a position-weighted sum (equal states give equal sums)."""
    out = []
    for x in jax.tree_util.tree_leaves(tree):
        x = np.asarray(x).astype(np.int64).reshape(-1)
        out.append(int((x * (np.arange(x.size) % 97 + 1)).sum()))
    return out


# Recorded from the search with the reservoirs in a StepHook (commit 6bc7343
# recorded them from the code before the move, with the loop's reservoir
# branches, and the same numbers held after it; they were recorded again when
# the tie-break stopped reading the model's key): (seed, action, root Q, root
# visits, nodes, reservoir counts, reservoir checksum, (action, obs key,
# num_invented, checksum) of the next belief from the most-offered reservoir).
_TIGER_POMCP = [
    (0, 0, [-15.885891914367676, -271.7124938964844, -150.4095458984375], [296, 1, 3], 47,
     [[171, 125], [1, 0], [1, 2]], [5112], [0, 1, 0, [4108]]),
    (1, 0, [-16.37309455871582, -156.4875030517578, -82.67144775390625], [289, 1, 10], 61,
     [[157, 132], [1, 0], [4, 6]], [5472], [0, 1, 0, [4383]]),
]
_TIGER_POMCP_REUSE = [
    (2, 1, [-182.63999938964844, -59.99905776977539, -138.82745361328125], [1, 196, 3], 47,
     [[1, 0], [103, 93], [1, 2]], [5091], [1, 1, 0, [2835]]),
]
_RS_POMCP = [
    (0, 7,
     [-0.6942307353019714, 0.0, -1.5926990509033203, 0.0, 0.0, -0.41078659892082214, 0.0,
      0.5630342960357666, -0.33171015977859497, 0.0, 0.0, -2.3953354358673096, 0.0],
     [13, 22, 9, 0, 0, 17, 22, 36, 20, 22, 22, 6, 22], 201,
     [[12, 0, 0], [21, 0, 0], [8, 0, 0], [0, 0, 0], [0, 0, 0], [10, 6, 0], [11, 10, 0],
      [15, 20, 0], [8, 11, 0], [9, 12, 0], [11, 10, 0], [4, 1, 0], [10, 11, 0]],
     [28803, 37119, 0], [1, 0, 43, [10432, 11094, 0]]),
]


def _check_recorded(model, belief, planner, rows):
    plan = jax.jit(lambda k, b, s: planner.plan(k, model, b, s))
    update = jax.jit(lambda k, b, s, a, o: planner.update(k, model, b, s, a, o))
    for seed, action, q, n, nodes, count, res, nxt in rows:
        st = planner.init(jax.random.key(100 + seed), model, belief)
        a, st, info = plan(jax.random.key(seed), belief, st)
        assert int(a) == action
        np.testing.assert_allclose(np.asarray(info["q_values"]), q, rtol=1e-6, atol=1e-6)
        assert np.asarray(info["visit_counts"]).tolist() == n and int(info["num_nodes"]) == nodes
        assert np.asarray(st.count).tolist() == count and _checksum(st.reservoir) == res
        c = np.asarray(st.count)
        act, slot = np.unravel_index(np.argmax(c), c.shape)
        okey = int(st.obs_keys[act, slot])
        nb, _ = update(jax.random.key(1000 + seed), belief, st, jnp.int32(act), jnp.int32(okey))
        assert [int(act), okey, int(nb.num_invented), _checksum(nb.states)] == nxt


@pytest.mark.slow
def test_pomcp_results_equal_the_recorded_ones(tiger):
    b = Particles.from_model(jax.random.key(1), tiger, 100)
    _check_recorded(tiger, b, pomcp(num_sims=300, max_depth=4, exploration_const=50.0),
                    _TIGER_POMCP)
    _check_recorded(tiger, b, pomcp(num_sims=200, max_depth=4, exploration_const=50.0,
                                    reuse_tree=True), _TIGER_POMCP_REUSE)
    rs = pj.make("rocksample-7-8", legal_moves_only=True)
    br = Particles.from_model(jax.random.key(0), rs, 64)
    _check_recorded(rs, br, pomcp(num_sims=200, max_depth=10, exploration_const=5.0,
                                  num_visits_init=1), _RS_POMCP)


def test_the_reservoir_hook_changes_only_the_extra(tiger):
    """POMCP's search is PO-UCT's plus the hook: with the same key and belief the
    trees are equal array for array, and only POMCP's carries reservoirs."""
    from pomdpjax.solvers.pouct import pouct

    # the planner, belief and compiled function of the recorded Tiger searches of
    # test_pomcp_results_equal_the_recorded_ones (one program for both tests)
    b = Particles.from_model(jax.random.key(1), tiger, 100)
    kw = dict(num_sims=300, max_depth=4, exploration_const=50.0)
    p, u = pomcp(**kw), pouct(**kw)
    k = jax.random.key(4)
    _, _, ip = jax.jit(lambda k, b, s: p.plan(k, tiger, b, s))(k, b, p.init(k, tiger, b))
    _, _, iu = jax.jit(lambda k: u.plan(k, tiger, b, ()))(k)
    tp, tu = ip["tree"], iu["tree"]
    assert tu.extra == () and int(tp.extra.count.sum()) == 300
    for f in ("stats", "branches", "links", "num_nodes", "num_sims"):
        np.testing.assert_array_equal(np.asarray(getattr(tp, f)), np.asarray(getattr(tu, f)))


def test_pomcp_for_time_keeps_the_reservoir_belief(tiger):
    """The time-budget POMCP planner's first chunk equals a count-budget search
    of as many simulations (same key), and its state feeds the reservoir update."""
    from pomdpjax.solvers.pomcp import pomcp_for_time

    b = Particles.from_model(jax.random.key(1), tiger, 50)
    timed = pomcp_for_time(1e-6, chunk_sims=64, max_sims=128, max_depth=3, exploration_const=50.0)
    st0 = timed.init(jax.random.key(0), tiger, b)
    a, st, info = timed.plan(jax.random.key(2), tiger, b, st0)
    assert int(info["num_sims"]) == 64 and int(st.count.sum()) == 64
    ref = pomcp(num_sims=64, max_depth=3, exploration_const=50.0, max_nodes=129)
    a2, st2, _ = jax.jit(lambda k: ref.plan(k, tiger, b, ref.init(k, tiger, b)))(jax.random.key(2))
    assert int(a) == int(a2)
    np.testing.assert_array_equal(np.asarray(st.count), np.asarray(st2.count))
    np.testing.assert_array_equal(np.asarray(st.reservoir), np.asarray(st2.reservoir))
    nb, _ = timed.update(jax.random.key(3), tiger, b, st, jnp.int32(LISTEN), jnp.int32(0))
    assert isinstance(nb, Particles) and nb.states.shape == b.states.shape
    timed.plan(jax.random.key(5), tiger, nb, st)
    assert len(timed.search._kernels) == 1
