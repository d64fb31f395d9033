"""Continuous (Box) actions through the engine: LightDark with continuous moves runs
through run_episode and evaluate, its return is differentiable with respect to the
action sequence, baseline policies follow the spec, tree planners refuse it."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs.lightdark import make_lightdark


@pytest.fixture(scope="module")
def problem():
    m = make_lightdark(continuous=True)
    return m, pj.envs.make_belief("lightdark", jax.random.key(0), m)


def _moves(n=4):
    return jnp.tile(jnp.array([[0.5, 0.25, 0.0]], jnp.float32), (n, 1))


def test_box_actions_run_through_run_episode_and_evaluate(problem):
    m, b0 = problem
    planner = pj.fixed_sequence_policy(_moves())
    ep = pj.run_episode(jax.random.key(1), m, m, b0, planner, 4)
    assert ep.actions.shape == (4, 3) and ep.actions.dtype == jnp.float32
    np.testing.assert_allclose(ep.actions, _moves())
    res = pj.evaluate(jax.random.key(1), m, m, b0, planner, num_episodes=4, max_steps=4)
    assert res.summary["episodes"] == 4 and res.summary["invalid_action_steps"] == 0
    assert np.all(np.isfinite(res.discounted_returns))


def test_the_return_is_differentiable_in_the_actions(problem):
    m, b0 = problem

    def ret(actions):
        planner = pj.fixed_sequence_policy(actions)
        return pj.run_episode(jax.random.key(1), m, m, b0, planner, 4).discounted_return

    acts = _moves()
    g = jax.grad(ret)(acts)
    assert g.shape == acts.shape and np.all(np.isfinite(g))
    # against central differences of the same episode (same key: same noise)
    eps = 1e-2
    for t, j in ((0, 0), (2, 1)):
        d = jnp.zeros_like(acts).at[t, j].set(eps)
        fd = (ret(acts + d) - ret(acts - d)) / (2 * eps)
        assert float(g[t, j]) == pytest.approx(float(fd), rel=2e-2, abs=1e-3)


def test_baseline_policies_follow_the_spec(problem):
    m, b0 = problem
    a, _, _ = pj.random_policy().plan(jax.random.key(3), m, b0, ())
    spec = m.action_spec
    assert a.shape == spec.shape
    assert np.all(a >= spec.low_array) and np.all(a <= spec.high_array)
    with pytest.raises(ValueError, match=r"actions\[1\] = \[2.0, 0.0, 0.0\] is outside"):
        pj.fixed_sequence_policy(jnp.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])).init(
            jax.random.key(0), m, b0)
    tiger = pj.make("tiger")
    with pytest.raises(ValueError, match=r"actions\[1\]=7 is out of range"):
        pj.fixed_sequence_policy([0, 7]).init(jax.random.key(0), tiger, None)


def test_tree_planners_refuse_box_actions(problem):
    m, b0 = problem
    with pytest.raises(TypeError, match="PO-UCT needs a model with a finite action set"):
        pj.make_solver("pouct", m, {"num_sims": 8})
    planner = pj.make_solver("pouct", pj.make("tiger"), {"num_sims": 8})
    with pytest.raises(TypeError, match="PO-UCT needs a model with a finite action set"):
        planner.init(jax.random.key(0), m, b0)          # a planner built for another model
