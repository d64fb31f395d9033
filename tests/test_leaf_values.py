"""The paper's leaf estimators: the fully observable MDPs of Laser Tag and Sub Hunt
(``mdp_q_values`` / ``mdp_leaf`` / ``mdp_policy``) and VDP Tag's ``to_next_ml``.

* Bellman equation, against the model's ``step`` sampled many times (independent of
  the value iteration's enumeration): at random states and every action, the
  sample mean of ``r + γ V(s')`` equals ``Q(s, a)`` within five standard errors
  (plus 1e-3), and ``V = max_a Q``;
* hand cases: Laser Tag on the opponent's cell, TAG pays ``tag_reward`` and ends
  the episode (``V = 10``); Sub Hunt with the target one step from its goal edge,
  ENGAGE within the kill radius is worth ``kill_reward`` (unaware) or
  ``p_aware_kill kill_reward`` (aware), and nothing from afar;
* the greedy policy's Monte-Carlo return from the initial states matches the
  mean ``V(s0)`` and beats the uniform random policy by many standard errors;
* ``to_next_ml`` moves straight at the target's next most likely position
  (continuous), or along the nearest of the ``n`` discrete angles;
* POMCPOW plans with each problem's leaf under ``jit``; same key, same action.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs.weighted import WeightedParticles
from pomdpjax.envs import lasertag as lt
from pomdpjax.envs import subhunt as sh
from pomdpjax.envs.vdptag import VDPTagState, make_vdptag, to_next_ml

SAMPLES = 1000


@pytest.fixture(scope="module")
def laser():
    model = lt.make_lasertag()
    return model, lt.mdp_q_values(model)


@pytest.fixture(scope="module")
def sub():
    model = sh.make_subhunt()
    return model, sh.mdp_q_values(model)


def _sampled_q(model, leaf, states, num_actions, key):
    """(mean, stderr) float64[n, A] of ``r + γ (1 - done) V(s')`` over SAMPLES steps."""
    gamma = float(model.discount)

    def one(k, s, a):
        out = model.step(k, s, a)
        v = jnp.where(out.done, 0.0, leaf(out.next_state, 1))
        return out.reward + gamma * v

    def per_state(k, s):
        keys = jax.random.split(k, (num_actions, SAMPLES))
        acts = jnp.arange(num_actions, dtype=jnp.int32)
        return jax.vmap(lambda ks, a: jax.vmap(lambda kk: one(kk, s, a))(ks))(keys, acts)

    n = jax.tree_util.tree_leaves(states)[0].shape[0]
    x = np.asarray(jax.jit(jax.vmap(per_state))(jax.random.split(key, n), states), np.float64)
    return x.mean(-1), x.std(-1, ddof=1) / math.sqrt(SAMPLES)


def _check_bellman(q_at, mean, se):
    q_at = np.asarray(q_at, np.float64)
    err = np.abs(mean - q_at)
    assert np.all(err <= 5.0 * se + 1e-3), (err.max(), q_at[err.argmax() // q_at.shape[1]])


def test_lasertag_bellman_and_hand_case(laser):
    model, q = laser
    v = lt.mdp_values(model, q)
    assert q.shape == (77, 77, 5) and np.all(np.isfinite(np.asarray(q)))
    assert np.allclose(v, np.max(np.asarray(q), -1))
    # bounded by the tag reward above and by always paying the step cost below
    assert float(v.max()) <= 10.0 + 1e-4 and float(v.min()) >= -1.0 / (1 - 0.95) - 1e-4
    rng = np.random.default_rng(0)
    r, o = rng.integers(0, 77, 40), rng.integers(0, 77, 40)
    cell = lambda i: np.stack([i % 11, i // 11], -1).astype(np.int32)  # noqa: E731
    states = lt.LaserTagState(jnp.asarray(cell(r)), jnp.asarray(cell(o)), jnp.zeros(40, bool))
    mean, se = _sampled_q(model, lt.mdp_leaf(model, q), states, 5, jax.random.key(1))
    _check_bellman(np.asarray(q)[r, o], mean, se)
    # hand case: on the opponent's cell TAG pays 10 and ends the episode
    same = lt.LaserTagState(jnp.asarray([5, 3]), jnp.asarray([5, 3]), jnp.asarray(False))
    i = 3 * 11 + 5
    assert float(q[i, i, lt.TAG]) == pytest.approx(10.0)
    # compiled once each, the table an argument (eager calls compile op by op)
    leaf = jax.jit(lambda q, s, n: lt.mdp_leaf(model, q)(s, n))
    assert float(leaf(q, same, 3)) == pytest.approx(10.0)
    assert int(jax.jit(lambda q, k, s: lt.mdp_policy(model, q)(k, s))(
        q, jax.random.key(0), same)) == lt.TAG
    done = lt.LaserTagState(same.robot, same.opponent, jnp.asarray(True))
    assert float(leaf(q, done, 3)) == 0.0
    # elsewhere TAG is worse than some move (it costs 10, a move 1)
    assert np.all(np.asarray(q)[r, o, lt.TAG][r != o] < np.asarray(q)[r, o, :4].max(-1)[r != o])


def _sub_state(own, target, goal, aware):
    return sh.SubState(jnp.asarray(own, jnp.int32), jnp.asarray(target, jnp.int32),
                       jnp.asarray(goal, jnp.int32), jnp.asarray(aware),
                       jnp.zeros(np.shape(goal), bool))


def test_subhunt_bellman_and_hand_case(sub):
    model, q = sub
    assert q.shape == (400, 400, 4, 2, 6) and np.all(np.isfinite(np.asarray(q)))
    leaf = sh.mdp_leaf(model, q)
    rng = np.random.default_rng(2)
    n = 30
    own = rng.integers(1, 21, (n, 2))
    target = np.clip(own + rng.integers(-4, 5, (n, 2)), 2, 19)       # near, off every edge
    target[n // 2:] = rng.integers(2, 20, (n - n // 2, 2))
    goal, aware = rng.integers(0, 4, n), rng.integers(0, 2, n).astype(bool)
    states = _sub_state(own, target, goal, aware)
    mean, se = _sampled_q(model, leaf, states, 6, jax.random.key(3))
    idx = lambda p: (p[:, 0] - 1) * 20 + p[:, 1] - 1  # noqa: E731
    _check_bellman(np.asarray(q)[idx(own), idx(target), goal, aware.astype(int)], mean, se)
    # hand cases: the target one step from its north edge, so every move ends it
    near, far = [5, 18], [15, 4]
    # compiled once each, the table an argument (eager calls compile op by op)
    leaf_at = jax.jit(lambda q, s, n: sh.mdp_leaf(model, q)(s, n))
    assert float(leaf_at(q, _sub_state(near, [5, 19], sh.NORTH, False), 0)) == pytest.approx(100.0)
    assert float(leaf_at(q, _sub_state(near, [5, 19], sh.NORTH, True), 0)) == pytest.approx(60.0)
    assert float(leaf_at(q, _sub_state(far, [5, 19], sh.NORTH, False), 0)) == pytest.approx(0.0)
    pol = jax.jit(lambda q, k, s: sh.mdp_policy(model, q)(k, s))
    assert int(pol(q, jax.random.key(0), _sub_state(near, [5, 19], sh.NORTH, False))) == sh.ENGAGE
    # on the goal edge (terminal) the value is 0
    assert float(leaf_at(q, _sub_state(near, [5, 20], sh.NORTH, False), 0)) == 0.0


def _returns(model, greedy, key, episodes, steps):
    """float64[2, episodes]: discounted returns on the fully observed MDP of the
    ``greedy`` policy (row 0) and of the uniform random one (row 1), from the same
    initial states (one compiled episode for both)."""
    gamma = float(model.discount)

    def episode(use_greedy, k):
        k0, k = jax.random.split(k)

        def body(c, kk):
            s, done, g, ret = c
            ka, ks = jax.random.split(kk)
            a = jnp.where(use_greedy, greedy(ka, s),
                          jax.random.randint(ka, (), 0, model.num_actions))
            out = model.step(ks, s, a.astype(jnp.int32))
            ret = ret + jnp.where(done, 0.0, g * out.reward)
            return (out.next_state, done | out.done, g * gamma, ret), None

        c0 = (model.init_state(k0), jnp.asarray(False), jnp.ones(()), jnp.zeros(()))
        return jax.lax.scan(body, c0, jax.random.split(k, steps))[0][3]

    run = jax.jit(jax.vmap(jax.vmap(episode, (None, 0)), (0, None)))
    keys = jax.random.split(key, episodes)
    return np.asarray(run(jnp.asarray([True, False]), keys), np.float64)


@pytest.mark.parametrize("name", ["lasertag", "subhunt"])
def test_greedy_policy_attains_v_and_beats_random(name, laser, sub):
    mod, (model, q) = (lt, laser) if name == "lasertag" else (sh, sub)
    steps = 100 if name == "lasertag" else 20                          # Sub Hunt: <= 19 steps
    key, n = jax.random.key(4), 300
    greedy, rand = _returns(model, mod.mdp_policy(model, q), key, n, steps)
    se = math.sqrt(greedy.var(ddof=1) / n + rand.var(ddof=1) / n)
    assert greedy.mean() > rand.mean() + 5 * se
    # V(s0) averaged over the same initial states (split as _returns does)
    # (one compiled program, the table an argument: eager calls compile op by op)
    @jax.jit
    def v_init(q, keys):
        s0 = jax.vmap(lambda k: model.init_state(jax.random.split(k)[0]))(keys)
        return jax.vmap(lambda s: mod.mdp_leaf(model, q)(s, 1))(s0)

    v0 = np.asarray(v_init(q, jax.random.split(key, n)), np.float64)
    tail = 20.0 * 0.95 ** steps if name == "lasertag" else 0.0       # the cut-off horizon
    assert abs(greedy.mean() - v0.mean()) <= 5 * greedy.std(ddof=1) / math.sqrt(n) + tail + 1e-3


def test_to_next_ml_heads_for_the_next_most_likely_target():
    model = make_vdptag(barriers=False)
    pol = to_next_ml(model)
    s = VDPTagState(jnp.asarray([0.0, 0.0]), jnp.asarray([2.0, 1.0]))
    a = pol(jax.random.key(0), s)
    assert a.shape == (2,) and float(a[1]) == 0.0 and 0.0 <= float(a[0]) < 2 * math.pi
    nxt = np.asarray(model.next_ml_target(s.target))
    new_agent = np.asarray(model.transition(jax.random.key(1), s, a).agent)
    # one move of agent_speed * step_size = 0.5 straight at the next target position
    assert np.linalg.norm(nxt - new_agent) == pytest.approx(np.linalg.norm(nxt) - 0.5, abs=1e-5)
    # discretised: the nearest of the n angles, never looking
    n = 8
    dm = make_vdptag(num_angles=n)
    dpol, cpol = to_next_ml(dm), to_next_ml(make_vdptag())
    keys = jax.random.split(jax.random.key(2), 64)
    states = jax.vmap(lambda k: VDPTagState(*jax.random.uniform(k, (2, 2), minval=-4,
                                                                maxval=4)))(keys)
    i = np.asarray(jax.vmap(lambda s: dpol(None, s))(states))
    ang = np.asarray(jax.vmap(lambda s: cpol(None, s))(states))[:, 0]
    assert np.all((i >= 0) & (i < n))
    gap = np.abs((((i + 0.5) * 2 * math.pi / n) - ang + math.pi) % (2 * math.pi) - math.pi)
    assert np.all(gap <= math.pi / n + 1e-5)


@pytest.mark.parametrize("name", ["lasertag", "subhunt", "vdptag"])
def test_pomcpow_plans_with_the_paper_leaf(name, laser, sub):
    if name == "lasertag":
        model, q = laser
        extra = {"leaf_value": lt.mdp_leaf(model, q), "exploration_const": 26.0}
    elif name == "subhunt":
        model, q = sub
        extra = {"leaf_value": sh.mdp_leaf(model, q), "exploration_const": 17.0}
    else:
        model = pj.make("vdptag")
        extra = {"rollout_policy": to_next_ml(model), "exploration_const": 110.0}
    planner = pj.make_solver("pomcpow", model, {"num_sims": 12, "max_depth": 4, "max_obs": 4,
                                                "num_particles": 8, **extra})
    belief = WeightedParticles.from_model(jax.random.key(0), model, 16)
    plan = jax.jit(lambda k: planner.plan(k, model, belief, planner.init(k, model, belief))[0])
    a1, a2 = plan(jax.random.key(5)), plan(jax.random.key(5))
    assert np.array_equal(np.asarray(a1), np.asarray(a2))
    assert np.all(np.isfinite(np.asarray(a1, np.float64)))


def test_registry_takes_the_paper_leaf_from_the_model():
    from pomdpjax.solvers import registry
    from pomdpjax.solvers.builtin import _widening_config

    def cfg(env, solver, **kw):
        spec = registry.solver_spec(solver)
        return _widening_config(pj.make(env), spec.config({"exploration_const": 1.0, **kw}),
                                solver)

    c = cfg("lasertag", "pomcpow")
    assert callable(c.leaf_value) and c.rollout_policy is None
    c = cfg("lasertag", "pft")
    assert c.leaf_value is None and callable(c.rollout_policy)
    c = cfg("vdptag", "pomcpow")
    assert c.leaf_value is None and callable(c.rollout_policy)
    c = cfg("lasertag", "pomcpow", leaf="rollout")
    assert c.leaf_value is None and c.rollout_policy is None
    mine = lambda s, n: jnp.zeros(())  # noqa: E731
    assert cfg("lasertag", "pomcpow", leaf_value=mine).leaf_value is mine
    c = cfg("tiger", "pomcpow")
    assert c.leaf_value is None and c.rollout_policy is None
    with pytest.raises(ValueError, match="leaf"):
        registry.solver_spec("pomcpow").config({"leaf": "mdp"})
