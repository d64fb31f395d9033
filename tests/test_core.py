"""Core contracts: model protocol, beliefs, runner; checked against independent truth."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pomdpjax as pj
from pomdpjax.beliefs import Gaussian, Histogram, Particles, WeightedParticles
from pomdpjax.envs.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT, make_tiger
from pomdpjax.models import BlackboxPOMDP, LinearGaussianPOMDP, tabular_pomdp
from pomdpjax.policies import Planner, belief_policy, belief_update, fixed_sequence_policy, random_policy
from pomdpjax.pytree import pytree_dataclass, replace
from pomdpjax.simulate import evaluate, run_episode

jax.config.update("jax_enable_x64", False)


@pytest.fixture(scope="module")
def tiger():
    return make_tiger()


def random_tabular(seed: int, S: int = 4, A: int = 2, O: int = 3):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S), size=(A, S))
    Ob = rng.dirichlet(np.ones(O), size=(A, S))
    R = rng.normal(size=(A, S, S))
    b0 = rng.dirichlet(np.ones(S))
    return tabular_pomdp(T, Ob, R, b0, 0.9)


# ----- exact beliefs ------------------------------------------------------------
def test_histogram_matches_hand_bayes_on_tiger(tiger):
    b = Histogram.from_model(tiger)
    # Two growls on the left: b(L) = .85^2 / (.85^2 + .15^2), computed by hand.
    b1 = b.update(None, tiger, LISTEN, 0)
    b2 = b1.update(None, tiger, LISTEN, 0)
    np.testing.assert_allclose(b1.probs, [0.85, 0.15], atol=1e-6)
    want = 0.85**2 / (0.85**2 + 0.15**2)
    np.testing.assert_allclose(b2.probs, [want, 1 - want], atol=1e-6)
    # Evidence of the second growl: p(o=L | b1) = .85 * .85 + .15 * .15.
    np.testing.assert_allclose(np.exp(b2.log_evidence), 0.85 * 0.85 + 0.15 * 0.15, atol=1e-6)
    # Left then right cancel out; opening a door resets to uniform.
    b3 = b1.update(None, tiger, LISTEN, 1)
    np.testing.assert_allclose(b3.probs, [0.5, 0.5], atol=1e-6)
    b4 = b2.update(None, tiger, OPEN_LEFT, 0)
    np.testing.assert_allclose(b4.probs, [0.5, 0.5], atol=1e-6)


def test_histogram_generic_path_equals_tabular_path(tiger):
    tab = tiger.as_tabular()
    b = Histogram.from_model(tiger)
    for a, o in [(0, 0), (0, 1), (0, 0), (2, 1), (0, 1)]:
        bg = b.update(None, tiger, a, o)
        bt = Histogram(b.probs, tab.enumerate_states(), b.log_evidence).update(None, tab, a, o)
        np.testing.assert_allclose(bg.probs, bt.probs, atol=1e-6)
        np.testing.assert_allclose(bg.log_evidence, bt.log_evidence, atol=1e-5)
        b = bg


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), a=st.integers(0, 1), o=st.integers(0, 2))
def test_histogram_update_is_bayes_rule(seed, a, o):
    m = random_tabular(seed)
    b = Histogram.create(np.asarray(m.b0))
    post = b.update(None, m, a, o)
    T, Ob = np.asarray(m.T, np.float64), np.asarray(m.O, np.float64)
    joint = (np.asarray(m.b0, np.float64) @ T[a]) * Ob[a, :, o]
    np.testing.assert_allclose(post.probs, joint / joint.sum(), atol=1e-5)
    np.testing.assert_allclose(float(np.asarray(post.probs).sum()), 1.0, atol=1e-5)
    np.testing.assert_allclose(float(np.exp(post.log_evidence)), joint.sum(), rtol=1e-4)


def test_histogram_impossible_observation_is_flagged_not_nan():
    T = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    O = np.array([[[1.0, 0.0], [1.0, 0.0]]])  # observation 1 never happens
    m = tabular_pomdp(T, O, np.zeros((1, 2)), [0.5, 0.5], 0.9)
    post = Histogram.from_model(m).update(None, m, 0, 1)
    assert np.all(np.isfinite(post.probs))
    assert np.isneginf(post.log_evidence)
    np.testing.assert_allclose(post.probs, [0.5, 0.5])


def test_gradient_flows_through_exact_belief_update(tiger):
    # d/dnoise of log p(o=left | uniform belief, listen) is 0 (it is always 1/2), while
    # the posterior b(L) = 1 - noise has derivative -1: both by hand.
    def post_left(noise):
        m = replace(tiger, observation_model=type(tiger.observation_model)(noise))
        return Histogram.from_model(m).update(None, m, LISTEN, 0).probs[0]

    np.testing.assert_allclose(jax.grad(post_left)(jnp.float32(0.15)), -1.0, atol=1e-5)


# ----- particle beliefs -----------------------------------------------------------
def exact_posterior(m, actions, obs):
    b = np.asarray(m.b0, np.float64)
    for a, o in zip(actions, obs):
        b = (b @ np.asarray(m.T[a], np.float64)) * np.asarray(m.O[a, :, o], np.float64)
        b /= b.sum()
    return b


HISTORY = ([0, 1, 0], [2, 0, 1])


def particle_probs(belief, S):
    return np.bincount(np.asarray(belief.states), minlength=S) / belief.num_particles


def weighted_probs(belief, S):
    w = np.exp(np.asarray(belief.log_weights, np.float64))
    return np.bincount(np.asarray(belief.states), weights=w, minlength=S)


@pytest.mark.parametrize("kind", ["weighted", "rejection"])
def test_particle_posterior_converges_to_exact(kind):
    """Total-variation distance to the exact posterior after 3 updates.

    Tolerance: Monte Carlo error shrinks like 1/sqrt(N); we require TV below
    2/sqrt(N) averaged over 4 seeds at N = 1e3, 1e4, 1e5, and that it decreases.
    """
    m = random_tabular(7)
    exact = exact_posterior(m, *HISTORY)
    cls = WeightedParticles if kind == "weighted" else Particles
    probs = weighted_probs if kind == "weighted" else particle_probs

    def run(key, n):
        b = cls.from_model(key, m, n)
        for i, (a, o) in enumerate(zip(*HISTORY)):
            b = b.update(jax.random.fold_in(key, i), m, jnp.int32(a), jnp.int32(o))
        return b

    errs = []
    for n in (1_000, 10_000, 100_000):
        step = jax.jit(lambda k: run(k, n))
        tv = np.mean([0.5 * np.abs(probs(step(jax.random.key(s)), 4) - exact).sum() for s in range(4)])
        assert tv < 2.0 / np.sqrt(n), (n, tv)
        errs.append(tv)
    assert errs[-1] < errs[0]


def test_rejection_reports_invented_particles_and_reinvigorates():
    T = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    O = np.array([[[0.999, 0.001], [0.0, 1.0]]])
    m = tabular_pomdp(T, O, np.zeros((1, 2)), [0.999, 0.001], 0.9)
    # each update compiled whole (eager calls compile op by op)
    update = jax.jit(lambda b: b.update(jax.random.key(0), m, 0, 1))
    b = Particles.from_states(jnp.zeros(100, jnp.int32), max_rounds=2)
    out = update(b)     # obs 1 is (nearly) impossible from state 0
    assert 98 <= int(out.num_invented) <= 100
    bad = Particles.from_states(jnp.zeros(100, jnp.int32), max_rounds=2,
                                reinvigorate=lambda k, s, a, o: jnp.int32(1))
    out = update(bad)
    # Slots not filled by accepted proposals are reinvigorated into state 1.
    assert int((np.asarray(out.states) == 1).sum()) >= int(out.num_invented)


def test_weighted_particles_resample_when_ess_low():
    m = random_tabular(3)
    b = WeightedParticles.from_model(jax.random.key(0), m, 500, resample_threshold=1.0)
    out = b.update(jax.random.key(1), m, 0, 0)
    np.testing.assert_allclose(np.asarray(out.log_weights), -np.log(500), rtol=1e-6)
    b = WeightedParticles.from_model(jax.random.key(0), m, 500, resample_threshold=0.0)
    out = b.update(jax.random.key(1), m, 0, 0)
    assert np.ptp(np.asarray(out.log_weights)) > 0
    assert 0 < float(out.ess) <= 500


# ----- Gaussian beliefs -----------------------------------------------------------
def linear_model():
    return LinearGaussianPOMDP(
        A=jnp.array([[1.0, 0.1], [0.0, 1.0]]), B=jnp.array([[0.0, 0.0], [0.0, 0.5], [0.0, -0.5]]),
        C=jnp.array([[1.0, 0.0]]), Q=jnp.array([[0.01, 0.0], [0.0, 0.04]]),
        Rn=jnp.array([[0.25]]), init_mean=jnp.zeros(2), init_cov=jnp.eye(2), goal=jnp.zeros(2))


def test_kalman_update_equals_closed_form():
    m = linear_model()
    mu0, P0 = np.array([0.3, -0.2]), np.array([[0.5, 0.1], [0.1, 0.3]])
    b = Gaussian.create(mu0, P0)
    a, o = 1, np.array([0.7], np.float32)
    out = b.update(None, m, a, o)
    A, B, C = (np.asarray(x, np.float64) for x in (m.A, m.B, m.C))
    Q, R = np.asarray(m.Q, np.float64), np.asarray(m.Rn, np.float64)
    mp = A @ mu0 + B[a]
    Pp = A @ P0 @ A.T + Q
    S = C @ Pp @ C.T + R
    K = Pp @ C.T @ np.linalg.inv(S)
    mu = mp + K @ (o - C @ mp)
    P = (np.eye(2) - K @ C) @ Pp
    np.testing.assert_allclose(out.mean, mu, atol=1e-5)
    np.testing.assert_allclose(out.cov, P, atol=1e-5)
    y = o - C @ mp
    log_ev = -0.5 * (y @ np.linalg.solve(S, y) + np.log(np.linalg.det(2 * np.pi * S)))
    np.testing.assert_allclose(out.log_evidence, log_ev, atol=1e-4)


def test_gaussian_rejects_bad_covariance():
    with pytest.raises(ValueError, match="cov must have shape"):
        Gaussian.create(np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="positive semi-definite"):
        Gaussian.create(np.zeros(2), -np.eye(2))


# ----- runner ---------------------------------------------------------------------
def test_same_key_same_episode(tiger):
    b0 = Histogram.from_model(tiger)
    run = jax.jit(lambda k: run_episode(k, tiger, tiger, b0, random_policy(), 20))
    e1, e2 = run(jax.random.key(3)), run(jax.random.key(3))
    chex_equal = jax.tree_util.tree_map(lambda x, y: np.testing.assert_array_equal(x, y), e1, e2)
    del chex_equal
    e3 = run(jax.random.key(4))
    assert not np.array_equal(e1.actions, e3.actions)


def test_batched_evaluate_equals_loop_of_single_episodes(tiger):
    b0 = Histogram.from_model(tiger)
    planner = fixed_sequence_policy([LISTEN, LISTEN, OPEN_LEFT])
    key = jax.random.key(11)
    res = evaluate(key, tiger, tiger, b0, planner, num_episodes=7, max_steps=12, chunk_size=3)
    run = jax.jit(lambda k: run_episode(k, tiger, tiger, b0, planner, 12))
    for i in range(7):
        ep = run(jax.random.fold_in(key, i))
        np.testing.assert_allclose(res.discounted_returns[i], ep.discounted_return, rtol=1e-6)
        np.testing.assert_allclose(res.returns[i], ep.undiscounted_return, rtol=1e-6)
        assert res.steps[i] == ep.steps
    # Discounted return by hand from the episode's rewards.
    ep = run(jax.random.fold_in(key, 0))
    np.testing.assert_allclose(ep.discounted_return,
                               np.sum(np.asarray(ep.rewards) * 0.95 ** np.arange(12)), rtol=1e-5)


def test_terminal_aware_runner():
    # State 0 -> 1 (terminal) deterministically with reward 5, then 1 would pay 100.
    T = np.array([[[0.0, 1.0], [0.0, 1.0]]])
    O = np.ones((1, 2, 1))
    R = np.array([[[0.0, 5.0], [0.0, 100.0]]])
    m = tabular_pomdp(T, O, R, [1.0, 0.0], 0.5, terminal=[False, True])
    ep = run_episode(jax.random.key(0), m, m, Histogram.from_model(m), random_policy(), 6)
    np.testing.assert_array_equal(ep.rewards, [5, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ep.active, [True, False, False, False, False, False])
    assert int(ep.steps) == 1 and bool(ep.terminated)
    assert float(ep.discounted_return) == 5.0


def test_belief_policy_listen_twice_beats_random(tiger):
    def listen_twice(key, b):
        # Listen until the belief is confident (two agreeing growls), then open away.
        p = b.probs[0]
        return jnp.where(p > 0.9, OPEN_RIGHT, jnp.where(p < 0.1, OPEN_LEFT, LISTEN))

    b0 = Histogram.from_model(tiger)
    smart = evaluate(jax.random.key(0), tiger, tiger, b0, belief_policy(listen_twice), 2000, 30)
    rand = evaluate(jax.random.key(0), tiger, tiger, b0, random_policy(), 2000, 30)
    assert smart.summary["mean_discounted_return"] > rand.summary["mean_discounted_return"] + 100
    assert smart.summary["mean_discounted_return"] > 0


def test_agent_and_environment_may_hold_different_models(tiger):
    # The agent believes listening is perfect; the world is noisy.
    agent_model = make_tiger(noise=0.0)
    env = pj.Environment.create(jax.random.key(0), tiger)
    agent = pj.Agent.create(jax.random.key(1), agent_model, Histogram.from_model(agent_model),
                            fixed_sequence_policy([LISTEN]))
    action, agent, _ = agent.plan(jax.random.key(2))
    env, out = env.step(jax.random.key(3), action)
    agent = agent.update(jax.random.key(4), action, out.observation)
    assert float(agent.belief.probs.max()) == pytest.approx(1.0)  # perfect-listening belief
    ep = run_episode(jax.random.key(5), tiger, agent_model, Histogram.from_model(agent_model),
                     fixed_sequence_policy([LISTEN]), 5)
    assert ep.actions.shape == (5,)


def test_blackbox_model_runs_with_particles_and_runner():
    tiger = make_tiger()

    def step_fn(params, key, s, a):
        out = tiger.step(key, s, a)
        return out.next_state, out.observation, out.reward * params["scale"], out.done

    bb = BlackboxPOMDP(params={"scale": jnp.float32(2.0)}, init_fn=lambda p, k: tiger.init_state(k),
                       step_fn=step_fn, num_actions=3, discount=0.95)
    b0 = Particles.from_model(jax.random.key(0), bb, 500)
    b1 = b0.update(jax.random.key(1), bb, jnp.int32(LISTEN), jnp.int32(0))
    assert abs(float(np.mean(np.asarray(b1.states) == 0)) - 0.85) < 0.06
    planner = Planner(lambda k, m, b: (), lambda k, m, b, s: (jnp.int32(LISTEN), s, {}), belief_update)
    ep = run_episode(jax.random.key(2), bb, bb, b0, planner, 4)
    np.testing.assert_allclose(ep.rewards, [-2.0] * 4)
    with pytest.raises(NotImplementedError, match="only step"):
        bb.observe(jax.random.key(0), 0, 0)


def test_user_written_belief_works_everywhere(tiger):
    @pytree_dataclass
    class CountingBelief(pj.Belief):
        """Tracks the log-odds of tiger-left from growls (a user's own belief)."""

        log_odds: jax.Array

        def sample(self, key):
            return (jax.random.uniform(key) > jax.nn.sigmoid(self.log_odds)).astype(jnp.int32)

        def update(self, key, model, action, observation):
            lr = jnp.log(0.85 / 0.15)
            step = jnp.where(observation == 0, lr, -lr)
            return CountingBelief(jnp.where(action == LISTEN, self.log_odds + step, 0.0))

    pol = belief_policy(lambda k, b: jnp.where(b.log_odds > 3, OPEN_RIGHT,
                                               jnp.where(b.log_odds < -3, OPEN_LEFT, LISTEN)))
    res = evaluate(jax.random.key(0), tiger, tiger, CountingBelief(jnp.float32(0.0)), pol, 500, 20)
    assert res.summary["mean_discounted_return"] > 0


def test_vmap_over_models_for_domain_randomisation(tiger):
    noises = jnp.array([0.0, 0.15, 0.4])

    def post(noise):
        m = replace(tiger, observation_model=type(tiger.observation_model)(noise))
        return Histogram.from_model(m).update(None, m, LISTEN, 0).probs[0]

    np.testing.assert_allclose(jax.vmap(post)(noises), 1 - noises, atol=1e-6)


# ----- bad input ------------------------------------------------------------------
def good_arrays():
    T = np.tile(np.eye(2), (2, 1, 1))
    O = np.full((2, 2, 2), 0.5)
    return T, O, np.zeros((2, 2)), np.array([0.5, 0.5])


def test_rows_that_do_not_sum_to_one_are_named():
    T, O, R, b0 = good_arrays()
    T[1, 0] = [0.7, 0.2]
    with pytest.raises(ValueError, match=r"T\[a=1, s=0\] sums to 0.9.*expected 1"):
        tabular_pomdp(T, O, R, b0, 0.95)
    O[0, 1] = [0.5, 0.6]
    T, _, _, _ = good_arrays()
    with pytest.raises(ValueError, match=r"O\[a=0, s_next=1\] sums to 1.1"):
        tabular_pomdp(T, O, R, b0, 0.95)
    m = tabular_pomdp(T, O, R, b0, 0.95, renormalize=True)
    np.testing.assert_allclose(m.O[0, 1], [0.5 / 1.1, 0.6 / 1.1], rtol=1e-6)


def test_negative_probability_is_named():
    T, O, R, b0 = good_arrays()
    T[0, 1] = [-0.1, 1.1]
    with pytest.raises(ValueError, match=r"T\[a=0, s=1, s_next=0\] = -0.1 is negative"):
        tabular_pomdp(T, O, R, b0, 0.95)


def test_mismatched_shapes_are_named():
    T, O, R, b0 = good_arrays()
    with pytest.raises(ValueError, match=r"O must have shape \[A=2, S=2, O\]"):
        tabular_pomdp(T, O[:, :1], R, b0, 0.95)
    with pytest.raises(ValueError, match=r"R must have shape"):
        tabular_pomdp(T, O, np.zeros((3, 2)), b0, 0.95)
    with pytest.raises(ValueError, match=r"b0 must have shape \[S=2\]"):
        tabular_pomdp(T, O, R, np.ones(3) / 3, 0.95)
    with pytest.raises(ValueError, match="discount"):
        tabular_pomdp(T, O, R, b0, 1.5)


def test_out_of_range_action_is_named(tiger):
    env = pj.Environment.create(jax.random.key(0), tiger)
    with pytest.raises(ValueError, match=r"action=3 is out of range: expected an integer in \[0, 3\)"):
        env.step(jax.random.key(1), 3)
    m = tiger.as_tabular()
    with pytest.raises(ValueError, match=r"action=-1 is out of range"):
        m.transition(jax.random.key(0), 0, -1)
    with pytest.raises(ValueError, match=r"actions\[1\]=7 is out of range"):
        run_episode(jax.random.key(0), tiger, tiger, Histogram.from_model(tiger),
                    fixed_sequence_policy([0, 7]), 3)


def test_unknown_environment_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown environment 'tigre'; valid names: .*tiger"):
        pj.make("tigre")


def test_bad_counts_and_keys(tiger):
    b0 = Histogram.from_model(tiger)
    with pytest.raises(ValueError, match="num_episodes must be a positive integer"):
        evaluate(jax.random.key(0), tiger, tiger, b0, random_policy(), 0, 10)
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        run_episode(jax.random.key(0), tiger, tiger, b0, random_policy(), 0)
    with pytest.raises(TypeError, match="key must be a jax.random key"):
        evaluate(0, tiger, tiger, b0, random_policy(), 3, 10)
    with pytest.raises(ValueError, match="probs sums to 1.1 over s: expected 1"):
        Histogram.create([0.5, 0.6])
    with pytest.raises(ValueError, match="num_particles must be positive"):
        Particles.from_model(jax.random.key(0), tiger, 0)


def test_non_integer_counts_are_named(tiger):
    b0 = Histogram.from_model(tiger)
    for kw, name in ((dict(num_episodes=10.5), "num_episodes"), (dict(max_steps=2.5), "max_steps"),
                     (dict(chunk_size=1.5), "chunk_size"), (dict(num_episodes=True), "num_episodes")):
        args = {**dict(num_episodes=4, max_steps=3), **kw}
        with pytest.raises(ValueError, match=f"{name} must be a positive integer, got "):
            evaluate(jax.random.key(0), tiger, tiger, b0, random_policy(), **args)
    with pytest.raises(ValueError, match="max_steps must be a positive integer, got 3.5"):
        run_episode(jax.random.key(0), tiger, tiger, b0, random_policy(), 3.5)


def _constant_planner(action) -> Planner:
    """A user's planner that always returns ``action`` as it is (no cast)."""
    return Planner(lambda k, m, b: (), lambda k, m, b, s: (action, s, {}), belief_update, "const")


def test_agent_model_must_match_the_environment(tiger):
    two = tabular_pomdp(np.ones((2, 2, 2)) / 2, np.ones((2, 2, 2)) / 2, np.zeros((2, 2, 2)),
                        [0.5, 0.5], 0.95)
    b0 = Histogram.from_model(two)
    msg = r"agent's model has action_spec Discrete\(n=2\) but the environment's has Discrete\(n=3\)"
    with pytest.raises(ValueError, match=msg):
        run_episode(jax.random.key(0), tiger, two, b0, random_policy(), 3)
    with pytest.raises(ValueError, match=msg):
        evaluate(jax.random.key(0), tiger, two, b0, random_policy(), 4, 3)
    # three actions, but observations of another shape and dtype
    bb = BlackboxPOMDP(params=(), init_fn=lambda p, k: jnp.int32(0),
                       step_fn=lambda p, k, s, a: (s, jnp.zeros(2), jnp.float32(0.0),
                                                   jnp.asarray(False)),
                       num_actions=3, discount=0.95)
    with pytest.raises(ValueError, match=r"agent's model has observation_spec .*shape=\(2,\), "
                                         r"dtype=float32.* but the environment's has .*shape=\(\)"):
        evaluate(jax.random.key(0), tiger, bb, Histogram.from_model(tiger), random_policy(), 4, 3)


def test_planner_actions_inside_evaluate_are_checked(tiger):
    b0 = Histogram.from_model(tiger)
    key = jax.random.key(3)
    with pytest.raises(TypeError, match=r"action of dtype float32: expected an integer action "
                                        r"in \[0, 3\)"):
        evaluate(key, tiger, tiger, b0, _constant_planner(jnp.float32(1.7)), 4, 3)
    # out of range inside jit: clipped into [0, 3) (7 acts as 2), counted and warned about
    with pytest.warns(RuntimeWarning, match="outside \\[0, num_actions\\) on 12 of 12 steps"):
        bad = evaluate(key, tiger, tiger, b0, _constant_planner(jnp.int32(7)), 4, 3)
    good = evaluate(key, tiger, tiger, b0, _constant_planner(jnp.int32(2)), 4, 3)
    np.testing.assert_array_equal(bad.discounted_returns, good.discounted_returns)
    np.testing.assert_array_equal(bad.invalid_actions, [3, 3, 3, 3])
    assert bad.summary["invalid_action_steps"] == 12 and good.summary["invalid_action_steps"] == 0
    ep = run_episode(key, tiger, tiger, b0, _constant_planner(jnp.int32(-1)), 3)
    assert int(ep.invalid_actions) == 3 and np.asarray(ep.actions).tolist() == [0, 0, 0]


def test_full_trees_and_depleted_particles_are_reported(tiger):
    def plan(k, m, b, s):
        return jnp.int32(LISTEN), s, {"tree_full": jnp.asarray(True)}

    perfect = make_tiger(noise=0.0)
    # every particle says "tiger left": an episode with the tiger right hears a growl
    # that no particle can produce, and the belief is depleted
    b0 = Particles.from_states(jnp.zeros((16,), jnp.int32))
    with pytest.warns(RuntimeWarning) as rec:
        res = evaluate(jax.random.key(0), perfect, perfect, b0,
                       Planner(lambda k, m, b: (), plan, belief_update, "full"), 8, 2)
    msgs = " ".join(str(w.message) for w in rec)
    assert "search tree was full on 16 of 16 steps" in msgs
    assert "particle belief was depleted" in msgs
    assert res.summary["tree_full_steps"] == 16
    # the tiger's side by episode: depleted on both steps when it is on the right
    depleted = res.info_sums["belief_depleted"]
    assert res.summary["belief_depleted_steps"] == int(depleted.sum()) > 0
    assert set(np.unique(depleted).tolist()) <= {0.0, 2.0}
    assert res.info["num_invented"].shape == (8, 2)


def test_device_array_and_model_building_compile_nothing():
    """``device_array`` (and so building a tabular model from host arrays) copies
    to the device without compiling: ``jnp.asarray`` of a NumPy array compiles a
    small program per shape and dtype, which cold solver runs paid dozens of."""
    import jax.monitoring

    from pomdpjax.pytree import device_array

    count = [0]

    def listen(event, duration, **_):
        count[0] += "backend_compile" in event

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        x = device_array(np.arange(17 * 3, dtype=np.float64).reshape(17, 3), np.float32)
        m = tabular_pomdp(np.full((2, 13, 13), 1 / 13), np.full((2, 13, 7), 1 / 7),
                          np.zeros((2, 13)), np.full(13, 1 / 13), 0.9)
        assert count[0] == 0
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert x.dtype == jnp.float32 and x.shape == (17, 3)
    np.testing.assert_array_equal(np.asarray(x), np.arange(51).reshape(17, 3))
    assert m.T.dtype == jnp.float32 and m.terminal.dtype == jnp.bool_
