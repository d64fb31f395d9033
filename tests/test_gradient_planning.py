"""Gradient planning through the Gaussian belief on continuous LightDark: the open-
loop plan lowers its cost and detours to the light, its belief dynamics against a
hand-written scalar Kalman recursion, jax.grad against central differences, the
feedback policy's training, determinism, errors, and both planners in evaluate."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs.lightdark import gaussian_belief, make_lightdark
from pomdpjax.solvers import gradient as gp

#: Threshold of the final belief's position variance, trace(P_T[:2, :2]).
FINAL_VARIANCE_MAX = 0.2
#: A small policy-training configuration (fast on CPU).
SMALL = gp.GradientPlanConfig(num_steps=100, batch_size=16, hidden=16,
                              policy_learning_rate=0.02)


@pytest.fixture(scope="module")
def problem():
    m = make_lightdark(continuous=True)
    return m, gaussian_belief(m)


@pytest.fixture(scope="module")
def plan(problem):
    m, b0 = problem
    return gp.optimize_plan(m, b0, gp.GradientPlanConfig())


@pytest.fixture(scope="module")
def policy(problem):
    m, b0 = problem
    return gp.train_feedback_policy(jax.random.key(0), m, b0, SMALL)


def test_optimised_plan_lowers_the_cost_and_detours_to_the_light(problem, plan):
    m, b0 = problem
    moves, costs = plan
    assert moves.shape == (12, 2) and costs.shape == (301,)
    assert np.all(np.abs(moves) <= m.max_move)
    assert float(costs[-1]) < 0.5 * float(costs[0])          # from the straight line
    means, covs = gp.ml_belief_rollout(m, b0.mean, b0.cov, moves)
    x = np.asarray(means[:, 0])
    assert x.max() > float(m.light_x) - 0.5                   # goes to the light ...
    assert x[-1] < x.max() - 3.0                              # ... then comes back
    assert np.linalg.norm(np.asarray(means[-1, :2] - m.goal)) < 0.5 * float(m.goal_radius)
    assert np.trace(np.asarray(covs[-1])[:2, :2]) < FINAL_VARIANCE_MAX
    # the straight line to the goal ends with a larger variance
    straight = np.tile((np.asarray(m.goal) - np.asarray(b0.mean[:2])) / 12, (12, 1))
    _, covs_s = gp.ml_belief_rollout(m, b0.mean, b0.cov, jnp.asarray(straight, jnp.float32))
    assert np.trace(np.asarray(covs_s[-1])[:2, :2]) > 2 * FINAL_VARIANCE_MAX


def test_ml_belief_rollout_matches_a_scalar_kalman_recursion(problem, plan):
    # Isotropic prior and noise: P stays p I_2, and under maximum-likelihood
    # observations the mean is the sum of the moves.
    m, b0 = problem
    moves = np.asarray(plan[0], np.float64)
    means, covs = gp.ml_belief_rollout(m, b0.mean, b0.cov, plan[0])
    xy, p = np.array([2.0, 2.0]), 1.0
    for t in range(moves.shape[0]):
        xy = xy + moves[t]
        p_pred = p + 0.1 ** 2
        r = 0.5 * (xy[0] - 5.0) ** 2 + 0.05 ** 2
        p = p_pred * r / (p_pred + r)
        np.testing.assert_allclose(np.asarray(means[t + 1, :2]), xy, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(covs[t + 1])[:2, :2], p * np.eye(2), rtol=1e-3,
                                   atol=1e-6)


def test_grad_of_the_cost_matches_central_differences(problem):
    m, b0 = problem
    cfg = gp.GradientPlanConfig()
    cost = jax.jit(lambda th: gp.plan_cost(m, b0.mean, b0.cov,
                                           gp.moves_from_params(th, m.max_move), cfg))
    theta = 0.3 * jax.random.normal(jax.random.key(3), (12, 2), jnp.float32)
    g = np.asarray(jax.grad(cost)(theta))
    eps = 1e-2
    for t, j in ((0, 0), (3, 1), (7, 0), (11, 1)):
        d = jnp.zeros_like(theta).at[t, j].set(eps)
        fd = (float(cost(theta + d)) - float(cost(theta - d))) / (2 * eps)
        assert g[t, j] == pytest.approx(fd, rel=2e-2, abs=2e-3), (t, j)


def test_policy_training_lowers_the_closed_loop_cost(problem, policy):
    m, b0 = problem
    params, losses = policy
    assert losses.shape == (SMALL.num_steps,) and np.all(np.isfinite(losses))
    held_out = jax.random.key(99)          # rollouts no training step saw
    before = gp.closed_loop_cost(gp.init_policy_params(jax.random.key(5), SMALL.hidden),
                                 m, b0, held_out, SMALL, num_rollouts=256)
    after = gp.closed_loop_cost(params, m, b0, held_out, SMALL, num_rollouts=256)
    assert float(after) < 0.5 * float(before)


def test_same_key_same_plan_and_policy(problem, plan, policy):
    m, b0 = problem
    moves2, costs2 = gp.optimize_plan(m, b0, gp.GradientPlanConfig())
    np.testing.assert_array_equal(np.asarray(moves2), np.asarray(plan[0]))
    params2, losses2 = gp.train_feedback_policy(jax.random.key(0), m, b0, SMALL)
    for k in params2:
        np.testing.assert_array_equal(np.asarray(params2[k]), np.asarray(policy[0][k]))
    params3, _ = gp.train_feedback_policy(jax.random.key(1), m, b0, SMALL)
    assert not np.allclose(np.asarray(params3["w1"]), np.asarray(policy[0]["w1"]))


def test_bad_input_names_the_argument(problem):
    m, b0 = problem
    with pytest.raises(ValueError, match=r"init_moves must have shape \[horizon=12, 2\]"):
        gp.optimize_plan(m, b0, init_moves=jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"initial_moves must have shape \[horizon=12, 2\]"):
        gp.open_loop_planner(initial_moves=jnp.zeros((12, 3)))
    with pytest.raises(ValueError, match="num_steps must be an int > 0"):
        gp.optimize_plan(m, b0, num_steps=0)
    with pytest.raises(ValueError, match="horizon must be an int > 0"):
        gp.GradientPlanConfig(horizon=0)
    with pytest.raises(ValueError, match="cov_weight must be >= 0"):
        gp.GradientPlanConfig(cov_weight=-1.0)
    with pytest.raises(TypeError, match=r"model must have continuous moves"):
        gp.optimize_plan(make_lightdark(), b0)
    with pytest.raises(TypeError, match=r"model must be a LightDark"):
        gp.open_loop_planner().init(jax.random.key(0), pj.make("tiger"), b0)
    with pytest.raises(TypeError, match=r"belief must be a Gaussian"):
        gp.optimize_plan(m, pj.Histogram.from_model(pj.make("tiger")))
    with pytest.raises(TypeError, match=r"key must be a jax.random.key"):
        gp.train_feedback_policy(0, m, b0, SMALL)
    with pytest.raises(TypeError, match=r"model must have continuous moves"):
        gp.feedback_planner({}).init(jax.random.key(0), make_lightdark(), b0)


def test_fixed_plan_is_optimised_in_init_executed_then_stop(problem, plan):
    m, b0 = problem
    moves = plan[0]
    planner = gp.open_loop_planner(gp.GradientPlanConfig(replan_steps=0))   # plans in init
    ep = pj.run_episode(jax.random.key(2), m, m, b0, planner, 14)
    np.testing.assert_allclose(np.asarray(ep.actions[:12, :2]), np.asarray(moves), atol=2e-3)
    np.testing.assert_array_equal(np.asarray(ep.actions[12]), [0.0, 0.0, 1.0])
    assert int(ep.steps) == 13


def test_planners_run_in_evaluate(problem, plan, policy):
    m, b0 = problem
    planners = {"receding": gp.open_loop_planner(gp.GradientPlanConfig(replan_steps=2),
                                                 initial_moves=plan[0]),
                "feedback": gp.feedback_planner(policy[0], SMALL)}
    for name, planner in planners.items():
        res = pj.evaluate(jax.random.key(1), m, m, b0, planner, num_episodes=16, max_steps=14)
        assert res.summary["episodes"] == 16 and res.summary["invalid_action_steps"] == 0, name
        assert np.all(res.terminated) and np.all(res.steps == 13), name   # 12 moves + STOP
        assert np.all(np.isfinite(res.discounted_returns)), name
        # the undiscounted return is minus the move costs the planner reports, plus
        # the STOP reward, +10 inside the goal radius and -10 outside
        stop_reward = res.returns + res.info_sums["move_cost"]
        assert np.all(np.isclose(np.abs(stop_reward), 10.0, atol=1e-3)), (name, stop_reward)
