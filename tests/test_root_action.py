"""The widening searches' first root action (``WideningConfig.root_action``) and VDP
Tag's ``root_to_next_ml`` (the POMCPOW paper's ``RootToNextMLFirst``)."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs import vdptag
from pomdpjax.solvers import make_solver, pft, pomcpow
from pomdpjax.solvers.builtin import WIDENING_PAPER_SETTINGS
from pomdpjax.solvers.widening import WideningConfig, tree_bound


@pytest.fixture(scope="module")
def tag():
    model = pj.make("vdptag")
    return model, pj.make_belief("vdptag", jax.random.key(0), model)


def test_next_ml_root_action_by_hand(tag):
    model, belief = tag
    a = np.asarray(vdptag.root_to_next_ml(model)(jax.random.key(1), belief))
    agent = np.asarray(belief.states.agent).mean(0)
    target = np.asarray(belief.states.target, np.float64).mean(0)
    h = float(model.dt)

    def f(p):   # the Van der Pol flow, written out here
        x, y = p
        return np.array([float(model.mu) * (x - x ** 3 / 3 - y), x / float(model.mu)])

    for _ in range(int(model.num_steps)):   # RK4, as VDPTag2.jl's next_ml_target
        k1 = f(target)
        k2 = f(target + h / 2 * k1)
        k3 = f(target + h / 2 * k2)
        k4 = f(target + h * k3)
        target = target + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    d = target - agent
    assert a[1] == 0.0                                       # it never looks
    np.testing.assert_allclose(a[0], math.atan2(d[1], d[0]) % (2 * math.pi), atol=1e-4)


def test_the_registry_root_holds_the_paper_action_first(tag):
    model, belief = tag
    want = np.asarray(vdptag.root_to_next_ml(model)(jax.random.key(0), belief))
    settings = {"num_sims": 24, "max_depth": 6, **WIDENING_PAPER_SETTINGS["pomcpow"]["vdptag"]}
    planner = make_solver("pomcpow", model, settings)          # root_action "paper"
    _, _, info = jax.jit(lambda k: planner.plan(k, model, belief, ()))(jax.random.key(5))
    tree = info["tree"]
    np.testing.assert_allclose(np.asarray(tree.actions[0, 0]), want, atol=1e-5)
    visits = np.asarray(tree.stats[0, :, 0])
    n_root, m = int(visits[-1]), int(tree.num_actions[0])
    assert n_root == 24 and 1 <= m <= tree_bound(settings["k_action"], settings["alpha_action"],
                                                 n_root)
    assert visits[0] >= 1                                    # the seeded action is searched


@pytest.mark.parametrize("module", [pomcpow, pft], ids=["pomcpow", "pft"])
def test_start_tree_seeds_the_root_only_when_asked(tag, module):
    model, belief = tag
    root = vdptag.root_to_next_ml(model)
    want = np.asarray(root(jax.random.key(0), belief))
    for fn, seeded in ((root, True), (None, False)):
        cfg = WideningConfig(num_sims=8, max_depth=4, k_action=30.0, alpha_action=1 / 30,
                             root_action=fn)
        tree, _ = jax.jit(lambda k: module.start_tree(cfg, model, belief, k))(jax.random.key(2))
        assert int(tree.num_actions[0]) == int(seeded)
        assert np.allclose(np.asarray(tree.actions[0, 0]), want, atol=1e-5) == seeded
        assert float(tree.stats[0, 0, 0]) == (0.0 if seeded else -1.0)   # no visits / empty slot


def test_root_action_is_checked_and_ignored_without_action_widening():
    with pytest.raises(TypeError, match="root_action"):
        WideningConfig(num_sims=4, max_depth=2, root_action=3)
    tiger = pj.make("tiger")
    b0 = pj.make_belief("tiger", jax.random.key(0), tiger)
    cfg = WideningConfig(num_sims=4, max_depth=2, root_action=lambda k, b: jnp.int32(2))
    tree, _ = pomcpow.start_tree(cfg, tiger, b0, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(tree.actions[0]), np.arange(3))   # every action, in order
    with pytest.raises(Exception, match="root_action"):
        make_solver("pomcpow", tiger, {"root_action": "first"})
