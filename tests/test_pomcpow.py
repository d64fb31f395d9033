"""POMCPOW and PFT-DPW (pomdpjax.solvers.pomcpow / .pft / .widening).

* with observation widening off (``k_observation`` huge, so every new
  observation gets a node) POMCPOW is POMCP: on Tiger and RockSample, over many
  seeds, the same modal greedy action and the same mean root Q-values within four
  standard errors of the difference (the seeds' own spread; a false alarm under
  equal means has probability below 1e-4 per action);
* progressive widening bounds every node's children by ceil(k N^alpha), checked
  over the whole tree arrays (continuous LightDark: Box actions and continuous
  observations, both widenings on);
* same key, same tree; ``vmap`` equals a loop; bad settings raise, naming them.
"""
from __future__ import annotations

import jax
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs.lightdark import make_lightdark
from pomdpjax.solvers.pft import pft
from pomdpjax.solvers.pomcp import pomcp
from pomdpjax.solvers.pomcpow import pomcpow
from pomdpjax.solvers.widening import WideningConfig, tree_bound

SEEDS = 48
NO_WIDENING = dict(k_observation=1e9, alpha_observation=0.5)


def _root_stats(planner, model, belief, sims_keys):
    plan = jax.jit(jax.vmap(lambda k: planner.plan(k, model, belief, ())[::2]))
    action, info = plan(sims_keys)
    return np.asarray(action), np.asarray(info["q_values"]), np.asarray(info["visit_counts"])


def _same_as_pomcp(model, belief, num_sims, max_depth, c):
    keys = jax.random.split(jax.random.key(7), SEEDS)
    a1, q1, n1 = _root_stats(pomcpow(num_sims=num_sims, max_depth=max_depth,
                                     exploration_const=c, **NO_WIDENING), model, belief, keys)
    a2, q2, n2 = _root_stats(pomcp(num_sims=num_sims, max_depth=max_depth,
                                   exploration_const=c), model, belief, keys)
    num_a = q1.shape[1]
    assert np.bincount(a1, minlength=num_a).argmax() == np.bincount(a2, minlength=num_a).argmax()
    se = np.sqrt(q1.var(0, ddof=1) / SEEDS + q2.var(0, ddof=1) / SEEDS)
    diff = np.abs(q1.mean(0) - q2.mean(0))
    assert np.all(diff <= 4.0 * se + 1e-3), (q1.mean(0), q2.mean(0), se)
    # the visits follow the same values: the greedy root action's share agrees too
    best = np.bincount(a2, minlength=num_a).argmax()
    share1, share2 = n1[:, best].mean() / num_sims, n2[:, best].mean() / num_sims
    assert abs(share1 - share2) <= 4.0 * np.sqrt(n1[:, best].var() / SEEDS + n2[:, best].var()
                                                 / SEEDS) / num_sims + 1e-3


def test_tiger_without_widening_is_pomcp():
    tiger = pj.make("tiger")
    belief = pj.Particles.from_model(jax.random.key(1), tiger, 200)
    _same_as_pomcp(tiger, belief, num_sims=300, max_depth=3, c=50.0)


def test_rocksample_without_widening_is_pomcp():
    rs = pj.make("rocksample-4-4")
    belief = pj.Particles.from_model(jax.random.key(2), rs, 200)
    _same_as_pomcp(rs, belief, num_sims=200, max_depth=6, c=10.0)


@pytest.fixture(scope="module")
def continuous_lightdark():
    model = make_lightdark(continuous=True)
    return model, pj.envs.make_belief("lightdark", jax.random.key(0), model)


WIDE = dict(exploration_const=10.0, k_action=2.0, alpha_action=0.3, k_observation=1.5,
            alpha_observation=0.25, num_particles=8)


def _check_bounds(tree, cfg):
    tree = jax.tree_util.tree_map(np.asarray, tree)     # the properties read on the host
    nv, na = np.asarray(tree.node_visits), np.asarray(tree.num_actions)
    av, nc = np.asarray(tree.action_visits), np.asarray(tree.num_children)
    used = np.asarray(tree.action_used)
    assert np.all(na <= tree_bound(cfg["k_action"], cfg["alpha_action"], nv))
    assert np.all(used.sum(-1) == na)
    assert np.all(nc <= tree_bound(cfg["k_observation"], cfg["alpha_observation"], av))
    assert na.max() > 1 and nc.max() > 1            # both widenings did widen


@pytest.mark.parametrize("solver", [pomcpow, pft])
def test_widening_bounds_same_key_and_vmap(solver, continuous_lightdark):
    model, belief = continuous_lightdark
    planner = solver(num_sims=150, max_depth=8, **WIDE)
    one = jax.jit(lambda k: planner.plan(k, model, belief, ()))
    keys = jax.random.split(jax.random.key(3), 3)
    batch = jax.jit(jax.vmap(lambda k: planner.plan(k, model, belief, ())))(keys)
    for i in range(len(keys)):
        a, _, info = one(keys[i])
        _check_bounds(info["tree"], WIDE)
        # row i of the batched arrays, sliced on the host (eager slices compile one by one)
        for x, y in zip(jax.tree_util.tree_leaves((a, info["tree"])),
                        jax.tree_util.tree_leaves((np.asarray(batch[0])[i], jax.tree_util.tree_map(
                            lambda t: np.asarray(t)[i], batch[2]["tree"])))):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-5)
        assert int(info["num_sims"]) == 150
        box = model.action_spec
        assert np.all(np.asarray(a) >= np.asarray(box.low_array) - 1e-6)
        assert np.all(np.asarray(a) <= np.asarray(box.high_array) + 1e-6)
    a0, _, i0 = one(keys[0])
    a1, _, i1 = one(keys[0])
    for x, y in zip(jax.tree_util.tree_leaves(i0["tree"]), jax.tree_util.tree_leaves(i1["tree"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("name, value, word", [
    ("k_observation", 0.0, "k_observation"), ("k_action", -1.0, "k_action"),
    ("alpha_observation", 1.0, "alpha_observation"), ("alpha_action", 0.0, "alpha_action"),
    ("alpha_observation", 1.5, "alpha_observation"), ("num_particles", 0, "num_particles")])
def test_bad_settings_raise(name, value, word):
    with pytest.raises(ValueError, match=word):
        WideningConfig(num_sims=10, max_depth=5, **{name: value})
    tiger = pj.make("tiger")
    for solver in ("pomcpow", "pft"):
        with pytest.raises(ValueError, match=word):
            pj.make_solver(solver, tiger, {name: value, "exploration_const": 1.0})


def test_misspelt_setting_and_missing_obs_log_prob():
    with pytest.raises(ValueError, match="k_observation"):
        pj.make_solver("pomcpow", pj.make("tiger"), {"k_observaton": 2.0})

    tiger = pj.make("tiger")

    class Blackbox:                                      # a simulator without obs_log_prob
        num_actions, discount = 3, 0.95
        step, init_state = tiger.step, tiger.init_state

    for planner in (pomcpow(num_sims=4, max_depth=2), pft(num_sims=4, max_depth=2)):
        with pytest.raises(TypeError, match="obs_log_prob"):
            planner.init(jax.random.key(0), Blackbox(), pj.Histogram.from_model(tiger))
