"""DESPOT / AR-DESPOT (pomdpjax.solvers.despot) against independent truth:

- a brute-force maximisation over every policy tree of the sampled scenarios
  (the DESPOT objective by its definition, in plain Python), which the root's
  bounds must bracket and, once the gap closes, equal;
- Tiger's exact finite-horizon value (value iteration with ``horizon``), which the
  sampled bounds bracket within a few standard errors of the K-scenario mean;
- monotone bounds over trials, same key same tree, vmap equal to a loop (the
  whole tree), Listen first on Tiger, and the settings' errors.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.sampling import split_pair
from pomdpjax.solvers import despot as D
from pomdpjax.solvers.vi import pruned_value_iteration

LISTEN = 0
TIGER = pj.make("tiger")
# small search of the exact tests: horizon 3, no regularisation, a gap fraction
# small enough that the search closes the root's gap
EXACT = D.DespotConfig(num_sims=400, max_depth=3, num_scenarios=200, regularization=0.0,
                       xi=0.05, upper_bound="rmax", max_nodes=512,
                       rollout_policy=lambda key, s: jnp.int32(LISTEN))
# a planner of the registry's kind (default lambda and xi, random rollouts, FIB)
PLAN = D.DespotConfig(num_sims=20, max_depth=8, num_scenarios=100, max_nodes=512)


@functools.lru_cache(maxsize=None)
def _exact_fns():
    upper = D.upper_bound_fn(EXACT, TIGER)
    init = jax.jit(lambda k, b: D.init_despot(EXACT, TIGER, k, b.sample, upper))
    trials = jax.jit(lambda t, n: D.run_trials(EXACT, TIGER, t, upper, n))
    return init, trials


@functools.lru_cache(maxsize=None)
def _planner():
    planner = D.despot_from_config(PLAN, TIGER)
    return planner, jax.jit(lambda k, b: planner.plan(k, TIGER, b, ()))


def _belief():
    return pj.Histogram.from_model(TIGER)


def _brute_force(tree: D.DespotTree, depth: int, gamma: float) -> float:
    """max over policy trees of (1/K) sum_k sum_t gamma^t r_k,t, each scenario k
    stepped at depth t on the key split_pair(fold_in(stream_k, t))[0]."""
    step = jax.jit(jax.vmap(lambda st, t, s, a: TIGER.step(split_pair(jax.random.fold_in(st, t))[0],
                                                           s, a), in_axes=(0, None, 0, None)))
    k = tree.members.shape[1]
    outcomes = {}

    def branch(prefix, states):
        for a in range(TIGER.num_actions):
            out = step(tree.streams, len(prefix), states, jnp.int32(a))
            outcomes[prefix + (a,)] = (np.asarray(out.reward), np.asarray(out.observation),
                                       np.asarray(out.done))
            if len(prefix) + 1 < depth:
                branch(prefix + (a,), out.next_state)

    branch((), tree.root_states)

    def value(prefix, mask):
        if len(prefix) == depth or not mask.any():
            return 0.0
        best = -math.inf
        for a in range(TIGER.num_actions):
            r, o, done = outcomes[prefix + (a,)]
            v = gamma ** len(prefix) * r[mask].sum() / k
            alive = mask & ~done
            for obs in np.unique(o[alive]):
                v += value(prefix + (a,), alive & (o == obs))
            best = max(best, v)
        return best

    return value((), np.ones(k, bool))


def test_bounds_bracket_brute_force_and_close():
    init, trials = _exact_fns()
    tree = init(jax.random.key(3), _belief())
    truth = _brute_force(tree, EXACT.max_depth, TIGER.discount)
    early = trials(tree, 2)
    lo, hi = float(early.lower[0]), float(early.upper[0])
    assert lo - 1e-3 <= truth <= hi + 1e-3
    assert hi - lo > 1.0                                  # still open after two trials
    done = trials(tree, EXACT.num_sims)
    assert int(done.num_trials) < EXACT.num_sims and int(done.node_overflow) == 0
    assert float(done.lower[0]) == pytest.approx(truth, abs=1e-3)
    assert float(done.upper[0]) == pytest.approx(truth, abs=1e-3)


def test_bounds_bracket_exact_finite_horizon_value():
    """The scenario mean estimates V_3(b0) with standard error at most
    (return range / 2) / sqrt(K); four of them are the tolerance."""
    init, trials = _exact_fns()
    exact = pruned_value_iteration(TIGER, horizon=EXACT.max_depth).value
    g = TIGER.discount
    span = (10.0 + 100.0) * (1 + g + g * g)
    tol = 4 * (span / 2) / math.sqrt(EXACT.num_scenarios)
    for seed in (0, 1):
        tree = trials(init(jax.random.key(seed), _belief()), EXACT.num_sims)
        assert float(tree.lower[0]) - tol <= exact <= float(tree.upper[0]) + tol
        assert int(D.despot_action(tree)) == LISTEN


def test_bounds_monotone_over_trials():
    init, trials = _exact_fns()
    tree = init(jax.random.key(7), _belief())
    lows, highs = [], []
    for _ in range(12):
        # a Python int, as the other tests pass: the same compiled trials (a traced
        # int32 array would compile them again)
        tree = trials(tree, int(tree.num_trials) + 1)
        lows.append(float(tree.lower[0]))
        highs.append(float(tree.upper[0]))
    assert all(b >= a for a, b in zip(lows, lows[1:]))
    assert all(b <= a for a, b in zip(highs, highs[1:]))
    assert lows[-1] > lows[0] and highs[-1] < highs[0]
    assert all(lo <= hi + 1e-4 for lo, hi in zip(lows, highs))


def _leaves(tree):
    out = []
    for x in jax.tree_util.tree_leaves(tree):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out.append(np.asarray(x))
    return out


def test_same_key_same_tree():
    init, trials = _exact_fns()
    t1 = trials(init(jax.random.key(11), _belief()), 6)
    t2 = trials(init(jax.random.key(11), _belief()), 6)
    for x, y in zip(_leaves(t1), _leaves(t2)):
        np.testing.assert_array_equal(x, y)
    t3 = trials(init(jax.random.key(12), _belief()), 6)
    assert any(x.shape != y.shape or (x != y).any() for x, y in zip(_leaves(t1), _leaves(t3)))


def test_planner_listens_first():
    _, plan = _planner()
    action, state, info = plan(jax.random.key(11), _belief())
    assert int(action) == LISTEN and state == ()
    assert int(info["num_sims"]) == PLAN.num_sims and not bool(info["tree_full"])
    assert float(info["lower"]) <= float(info["upper"])
    assert int(jnp.argmax(info["q_lower"])) == LISTEN


def test_vmap_equals_loop():
    init, trials = _exact_fns()
    keys = jax.random.split(jax.random.key(5), 2)
    b = _belief()
    batched = jax.jit(jax.vmap(lambda k: trials(init(k, b), 8)))(keys)
    for i in range(len(keys)):
        one = trials(init(keys[i], b), 8)
        # row i of each batched leaf, sliced on the host (eager slices compile one by one)
        for x, y in zip([v[i] for v in _leaves(batched)], _leaves(one)):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("setting, value, words", [
    ("num_scenarios", 0, "num_scenarios"), ("regularization", -0.1, "lambda"),
    ("xi", 0.0, "xi"), ("xi", 1.5, "xi"), ("max_depth", 0, "max_depth"),
    ("num_sims", -1, "num_sims"), ("upper_bound", "tight", "upper_bound"),
])
def test_bad_settings_raise(setting, value, words):
    with pytest.raises(ValueError, match=words):
        D.DespotConfig(**{setting: value})


@pytest.mark.parametrize("setting, value", [
    ("num_scenarios", 0), ("regularization", -1.0), ("xi", 0.0), ("xi", 2.0), ("max_depth", 0)])
def test_registry_names_the_setting(setting, value):
    with pytest.raises(ValueError, match=setting):
        pj.make_solver("despot", TIGER, {setting: value})
    with pytest.raises(ValueError, match="did you mean"):
        pj.make_solver("despot", TIGER, {"num_scenario": 10})
