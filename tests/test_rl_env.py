"""pomdpjax.rl: the gymnax-style environment API, its spaces and wrappers.

Each registered environment runs a gymnax-style training loop (vmapped reset,
``lax.scan`` over vmapped steps under AutoReset + TimeLimit, random actions from
``action_space(params).sample``) once, compiled once; the other tests use Tiger
and RockSample(4, 4), whose programs compile in a second or two.
"""
from __future__ import annotations

import importlib.util
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax import rl
from pomdpjax.beliefs import Gaussian, Particles
from pomdpjax.envs.rocksample import RockBelief
from pomdpjax.models import specs
from pomdpjax.rl import spaces

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "pomdp")
TIGER_FILE = os.path.join(SHARED, "Tiger.pomdp")


def _has_mjx() -> bool:
    try:
        return importlib.util.find_spec("mujoco") is not None and \
            importlib.util.find_spec("mujoco.mjx") is not None
    except (ImportError, ValueError):
        return False


# One concrete instance of every registered name or pattern (checked below).
REGISTERED = ["tiger", "rocksample-4-4", "tag", "lightdark", "loadunload", "mos-5x5-1t-1o",
              "mos-world0", "search3d-4n-2k", "lasertag", "simple-lightdark", "subhunt", "vdptag",
              "vdptag-4", "search3d-mjx-small"]
# search3d-mjx-large is search3d-mjx-small's factory on an 8^3 scene: its compile
# alone would exceed this file's time budget.
NOT_RUN = {"search3d-mjx-large"}
LOOP_CASES = [
    *REGISTERED[:-1],
    pytest.param("search3d-mjx-small", marks=[
        pytest.mark.slow,
        pytest.mark.skipif(not _has_mjx(), reason="mujoco.mjx does not import (the mjx extra)")]),
    pytest.param(TIGER_FILE, id="Tiger.pomdp", marks=pytest.mark.skipif(
        not os.path.isfile(TIGER_FILE), reason=f"shared model file {TIGER_FILE} is absent")),
]


def test_every_registered_name_has_a_case():
    for name in sorted(set(pj.list_envs()) - NOT_RUN):
        rx = re.compile("^" + re.sub(r"\\\{\w+\\\}", r"\\d+", re.escape(name)) + "$")
        assert any(rx.match(c) for c in REGISTERED), f"no test case for registered env {name!r}"


class CheckObs(rl.Wrapper):
    """Records in ``info["raw_ok"]`` whether the wrapped env's observation lies in
    its own observation space."""

    def step(self, key, state, action, params=None):
        obs, state, r, term, trunc, info = self.env.step(key, state, action, params)
        ok = self.env.observation_space(params).contains(obs)
        return obs, state, r, term, trunc, dict(info, raw_ok=ok)


def training_loop(env, params, key, batch, steps):
    """A gymnax-style loop: vmapped reset, scan over vmapped steps, random actions."""
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, batch), params)
    space = env.action_space(params)

    def body(carry, k):
        obs, state = carry
        k_a, k_s = jax.random.split(k)
        action = jax.vmap(space.sample)(jax.random.split(k_a, batch))
        out = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(k_s, batch), state,
                                                         action, params)
        a_ok = jax.vmap(space.contains)(action)
        o_ok = jax.vmap(env.observation_space(params).contains)(out[0])
        return (out[0], out[1]), (out[0], out[2], out[3], out[4], out[5], a_ok, o_ok)

    _, trace = jax.lax.scan(body, (obs, state), jax.random.split(k_run, steps))
    return obs, trace


@pytest.mark.parametrize("name", LOOP_CASES)
def test_training_loop_runs_on_every_environment(name):
    base = rl.make(name)
    env = rl.AutoReset(rl.TimeLimit(rl.PrevActionObservation(rl.FlattenObservation(
        CheckObs(base))), max_steps=2))
    params = env.default_params
    obs0, (obs, reward, term, trunc, info, a_ok, o_ok) = jax.jit(
        training_loop, static_argnums=(0, 3, 4))(env, params, jax.random.key(0), 2, 3)
    d = env.obs_size
    assert obs0.shape == (2, d) and obs.shape == (3, 2, d) and obs.dtype == jnp.float32
    assert np.all(np.asarray(obs0[:, -1]) == 1.0)                      # first-step flag at reset
    assert reward.shape == (3, 2) and reward.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(reward)))
    assert bool(a_ok.all()), "a sampled action is outside action_space"
    assert bool(o_ok.all()), "a wrapped observation is outside observation_space"
    assert bool(info["raw_ok"].all()), "a raw observation is outside the GymEnv's observation_space"
    assert info["final_observation"].shape == (3, 2, d)
    done = np.asarray(term | trunc)
    # Every episode starts at step 0, so with max_steps=2 the second step ends it
    # unless the first one did.
    assert np.all(done[0] | done[1])


def _raw_obs_is_null(name):
    env = rl.make(name)
    obs, _ = env.reset(jax.random.key(3))
    zeros = jax.tree_util.tree_map(jnp.zeros_like, obs)
    return jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), obs, zeros))


def test_reset_gives_the_null_observation():
    for name in ("tiger", "lightdark", "mos-5x5-1t-1o"):
        assert _raw_obs_is_null(name), name


# ----- auto-reset -------------------------------------------------------------

def _autoreset_trace(env, key, actions):
    """Scan AutoReset(env) over ``actions``; returns (keys, states before, outputs)."""
    obs, state = env.reset(jax.random.key(99))
    keys = jax.random.split(key, actions.shape[0])

    def body(state, xs):
        k, a = xs
        o, nxt, r, term, trunc, info = env.step(k, state, a)
        return nxt, (state, o, nxt, r, term, trunc, info["final_observation"])

    return keys, jax.lax.scan(body, state, (keys, actions))[1]


def test_auto_reset_draws_fresh_initial_states_from_the_step_key():
    inner = rl.TimeLimit(rl.make("tiger"), max_steps=1)     # every step ends an episode
    env = rl.AutoReset(inner)
    n = 40
    keys, (_, _, nxt, *_) = jax.jit(_autoreset_trace, static_argnums=0)(
        env, jax.random.key(1), jnp.zeros(n, jnp.int32))
    tigers = np.asarray(rl.base_state(nxt).state)
    assert 0 < tigers.sum() < n, f"the tiger never moves across {n} resets: {tigers}"
    # Each new episode's state is reset(k_reset) with k_reset split from that step's key.
    expected = jax.jit(jax.vmap(lambda k: inner.reset(jax.random.split(k)[1])[1]))(keys)
    np.testing.assert_array_equal(tigers, np.asarray(expected.state))
    assert np.all(np.asarray(rl.base_state(nxt).time) == 0)

    rs = rl.AutoReset(rl.TimeLimit(rl.make("rocksample-4-4"), max_steps=1))
    _, (_, _, nxt, *_) = jax.jit(_autoreset_trace, static_argnums=0)(
        rs, jax.random.key(2), jnp.zeros(20, jnp.int32))
    rocks = np.asarray(rl.base_state(nxt).state.rocks)
    assert len({tuple(r) for r in rocks}) > 1, "RockSample's rocks are the same after every reset"


def test_final_observation_and_outputs_match_an_unwrapped_step():
    inner = rl.TimeLimit(rl.FlattenObservation(rl.make("rocksample-4-4")), max_steps=3)
    env = rl.AutoReset(inner)
    actions = jax.random.randint(jax.random.key(5), (12,), 0, 9)
    keys, (before, obs, nxt, r, term, trunc, final) = jax.jit(
        _autoreset_trace, static_argnums=0)(env, jax.random.key(4), actions)

    @jax.jit
    def reference(keys, before, actions):                # the unwrapped env, same keys
        k_step, k_reset = jax.vmap(jax.random.split, out_axes=1)(keys)
        return jax.vmap(inner.step)(k_step, before, actions), jax.vmap(inner.reset)(k_reset)

    ref, (ref_obs0, ref_state0) = reference(keys, before, actions)
    np.testing.assert_array_equal(np.asarray(final), np.asarray(ref[0]))
    np.testing.assert_array_equal(np.asarray(r), np.asarray(ref[2]))
    np.testing.assert_array_equal(np.asarray(term), np.asarray(ref[3]))
    np.testing.assert_array_equal(np.asarray(trunc), np.asarray(ref[4]))
    done = np.asarray(ref[3] | ref[4])
    assert done.any() and not done.all()
    want_obs = np.where(done[:, None], np.asarray(ref_obs0), np.asarray(ref[0]))
    np.testing.assert_array_equal(np.asarray(obs), want_obs)
    want_rocks = np.where(done[:, None], np.asarray(ref_state0.state.rocks),
                          np.asarray(ref[1].state.rocks))
    np.testing.assert_array_equal(np.asarray(nxt.state.rocks), want_rocks)


# ----- determinism, vmap ------------------------------------------------------

def _run_one(env, key):
    obs, state = env.reset(key)

    def body(c, k):
        obs, state = c
        k_a, k_s = jax.random.split(k)
        a = env.action_space().sample(k_a)
        obs, state, r, term, trunc, _ = env.step(k_s, state, a)
        return (obs, state), (obs, r, term | trunc)

    return jax.lax.scan(body, (obs, state), jax.random.split(key, 6))[1]


def test_same_key_same_trajectory_and_vmap_equals_a_loop():
    env = rl.AutoReset(rl.TimeLimit(rl.FlattenObservation(rl.make("tiger")), 3))
    run = jax.jit(_run_one, static_argnums=0)
    a, b, c = run(env, jax.random.key(7)), run(env, jax.random.key(7)), run(env, jax.random.key(8))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, c))
    keys = jax.random.split(jax.random.key(9), 4)
    batched = jax.jit(jax.vmap(lambda k: _run_one(env, k)))(keys)
    for i in range(4):
        single = run(env, keys[i])
        for x, y in zip(batched, single):
            np.testing.assert_array_equal(np.asarray(x[i]), np.asarray(y))


# ----- checks -----------------------------------------------------------------

def test_bad_action_and_params_raise_naming_the_argument():
    env = rl.make("tiger")
    key = jax.random.key(0)
    _, state = env.reset(key)
    with pytest.raises(ValueError, match=r"action=3 is out of range"):
        env.step(key, state, 3)
    with pytest.raises(ValueError, match="action"):
        env.step(key, state, -1)
    with pytest.raises(TypeError, match="action"):
        env.step(key, state, 1.5)
    wrapped = rl.AutoReset(rl.TimeLimit(rl.FlattenObservation(env), 5))
    with pytest.raises(ValueError, match="action"):
        wrapped.step(key, state, 7)
    with pytest.raises(TypeError, match="params"):
        env.step(key, state, 0, pj.make("rocksample-4-4"))
    with pytest.raises(TypeError, match="params"):
        env.reset(key, pj.make("loadunload"))
    rs = rl.make("rocksample-4-4")
    with pytest.raises(TypeError, match="params"):           # same class, other static fields
        rs.reset(key, pj.make("rocksample-5-5"))
    with pytest.raises(TypeError, match="params"):           # checked inside jit too (static)
        jax.jit(rs.reset)(key, pj.make("rocksample-5-5"))
    with pytest.raises(TypeError, match="state"):
        env.step(key, state.state, 0)


def test_inside_jit_out_of_range_actions_are_clipped():
    env = rl.make("tiger")
    key = jax.random.key(3)
    _, state = env.reset(key)
    step = jax.jit(env.step)
    for bad, clipped in ((7, 2), (-4, 0)):
        got, want = step(key, state, bad), env.step(key, state, clipped)
        assert int(got[1].last_action) == clipped
        for x, y in zip(jax.tree_util.tree_leaves(got[:5]), jax.tree_util.tree_leaves(want[:5])):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_terminated_state_is_absorbing():
    env = rl.make("rocksample-4-4")
    _, state = env.reset(jax.random.key(0))
    done = rl.EnvState(state.state, jnp.asarray(4, jnp.int32), state.last_action, jnp.asarray(True))
    obs, nxt, r, term, trunc, _ = env.step(jax.random.key(1), done, 1)
    assert float(r) == 0.0 and bool(term) and not bool(trunc)
    assert int(obs) == 0 and int(nxt.time) == 4
    for x, y in zip(jax.tree_util.tree_leaves(nxt.state), jax.tree_util.tree_leaves(state.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_step_matches_the_model_step_and_time_limit_truncates():
    env = rl.make("rocksample-4-4")
    model = env.default_params
    key = jax.random.key(11)
    _, state = env.reset(key)
    obs, nxt, r, term, trunc, info = env.step(key, state, 4)
    ref = model.step(key, state.state, 4)
    assert int(obs) == int(ref.observation) and float(r) == float(ref.reward)
    assert bool(term) == bool(ref.done) and not bool(trunc) and info == {}
    assert int(nxt.time) == 1 and int(nxt.last_action) == 4
    limited = rl.TimeLimit(env, 2)
    s = limited.reset(key)[1]
    truncs = []
    for i in range(3):
        _, s, _, _, tr, _ = limited.step(jax.random.key(i), s, 1)
        truncs.append(bool(tr))
    assert truncs == [False, True, True]


def test_make_errors():
    with pytest.raises(FileNotFoundError, match="nowhere.pomdp"):
        rl.make("nowhere.pomdp")
    with pytest.raises(ValueError, match="unknown environment"):
        rl.make("no-such-env")


def test_env_members():
    env = rl.make("tiger")
    assert env.name == "tiger" and env.num_actions == 3
    assert env.action_space() == spaces.Discrete(3) and env.observation_space() == spaces.Discrete(2)
    assert env.default_params is env.default_params
    flat = rl.FlattenObservation(env)
    assert flat.obs_size == 2 and flat.num_actions == 3 and flat.name == "tiger"
    assert rl.make("rocksample-4-4").observation_space() == spaces.Discrete(3)   # num_obs


# ----- observation wrappers ---------------------------------------------------

def test_flatten_and_prev_action_observations():
    env = rl.PrevActionObservation(rl.FlattenObservation(rl.make("tiger")))
    assert env.obs_size == 2 + 3 + 1
    key = jax.random.key(0)
    obs, state = env.reset(key)
    np.testing.assert_array_equal(np.asarray(obs), [1, 0, 0, 0, 0, 1])   # one-hot null obs 0
    obs, state, *_ = env.step(key, state, 2)
    assert np.asarray(obs)[2:].tolist() == [0, 0, 1, 0]
    raw = rl.make("tiger").step(key, rl.make("tiger").reset(key)[1], 2)[0]
    np.testing.assert_array_equal(np.asarray(obs)[:2], np.eye(2)[int(raw)])
    with pytest.raises(TypeError, match="FlattenObservation"):
        rl.PrevActionObservation(rl.make("tiger"))
    mos = rl.FlattenObservation(rl.make("mos-5x5-1t-1o"))
    assert mos.obs_size == 3 + 1 + 1 + 1 + 1                     # pose, last_look, finds, cell, found


def _listen_key(env, obs_wanted, start=0):
    """The first key whose listen (action 0) makes Tiger emit ``obs_wanted``."""
    raw = rl.make("tiger")
    _, s = env.reset(jax.random.key(0))
    for i in range(start, start + 50):
        k = jax.random.key(i)
        if int(raw.step(jax.random.split(k)[0], s.inner, 0)[0]) == obs_wanted:
            return k
    raise AssertionError("no key found")


def test_belief_observation_is_tiger_bayes_update():
    env = rl.BeliefObservation(rl.make("tiger"))
    obs, state = env.reset(jax.random.key(0))
    np.testing.assert_allclose(np.asarray(obs), [0.5, 0.5])
    obs, state, *_ = env.step(_listen_key(env, 0), state, 0)        # listen, hear left
    left = 0.5 * 0.85 / (0.5 * 0.85 + 0.5 * 0.15)
    np.testing.assert_allclose(np.asarray(obs), [left, 1 - left], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(obs), np.asarray(state.belief.probs))
    k = _listen_key(env, 0, start=50)
    raw = int(rl.make("tiger").step(jax.random.split(k)[0], state.inner, 0)[0])
    obs, state, *_ = env.step(k, state, 0)                          # hear left again
    p = 0.85 ** 2 / (0.85 ** 2 + 0.15 ** 2)
    assert raw == 0
    np.testing.assert_allclose(np.asarray(obs), [p, 1 - p], rtol=1e-5)
    assert env.observation_space().contains(obs)


def test_belief_observation_restarts_its_belief_on_auto_reset():
    env = rl.AutoReset(rl.TimeLimit(rl.BeliefObservation(rl.make("tiger")), 2))
    _, (_, obs, nxt, r, term, trunc, final) = jax.jit(_autoreset_trace, static_argnums=0)(
        env, jax.random.key(6), jnp.zeros(6, jnp.int32))               # listen throughout
    done = np.asarray(term | trunc)
    np.testing.assert_array_equal(done, [False, True] * 3)
    np.testing.assert_allclose(np.asarray(obs)[done], 0.5)            # a fresh prior
    np.testing.assert_allclose(np.asarray(obs)[~done], np.asarray(nxt.belief.probs)[~done])
    p2 = 0.85 ** 2 / (0.85 ** 2 + 0.15 ** 2)
    after_one, after_two = np.asarray(final)[0::2, 0], np.asarray(final)[1::2, 0]
    assert np.all(np.min(np.abs(after_one[:, None] - [0.15, 0.85]), axis=1) < 1e-5)
    assert np.all(np.min(np.abs(after_two[:, None] - [1 - p2, 0.5, p2]), axis=1) < 1e-5)


def test_belief_observation_with_a_given_factory_and_features():
    model = pj.make("rocksample-4-4")
    env = rl.BeliefObservation(rl.make("rocksample-4-4"),
                               belief_factory=lambda key, m: RockBelief.from_model(m))
    assert env.observation_space().shape == (4,)
    obs, state = env.reset(jax.random.key(0))
    np.testing.assert_allclose(np.asarray(obs), 0.5)
    b = RockBelief.from_model(model)
    inner = state.inner
    for i, a in enumerate((5, 6, 2, 5)):                            # checks and a move
        k = jax.random.key(20 + i)
        raw = rl.make("rocksample-4-4").step(jax.random.split(k)[0], inner, a)
        obs, state, *_ = env.step(k, state, a)
        b = b.update(None, model, a, raw[0])
        inner = raw[1]
        np.testing.assert_allclose(np.asarray(obs), np.asarray(b.p_good), rtol=1e-6)
    with pytest.raises(TypeError, match="innermost"):
        rl.BeliefObservation(rl.FlattenObservation(rl.make("tiger")))


def test_belief_features_of_particles_and_gaussians():
    states = {"x": jnp.array([[0.0, 1.0], [2.0, 3.0], [4.0, 8.0]]), "k": jnp.array([1, 1, 4])}
    f = rl.belief_features(Particles.from_states(states))
    x = np.array([[1, 0, 1], [1, 2, 3], [4, 4, 8]], np.float64)        # leaves in key order: k, x
    np.testing.assert_allclose(np.asarray(f), np.concatenate([x.mean(0), x.std(0)]), rtol=1e-6)
    g = Gaussian.create(jnp.array([1.0, -2.0]), jnp.array([[2.0, 0.5], [0.5, 3.0]]))
    np.testing.assert_allclose(np.asarray(rl.belief_features(g)), [1, -2, 2, 3])
    with pytest.raises(TypeError, match="features"):
        rl.belief_features(object())


# ----- spaces -----------------------------------------------------------------

def test_spaces_sample_and_contains():
    key = jax.random.key(0)
    d = spaces.Discrete(4)

    def draws_of(space, n):
        """``n`` draws and whether each is in the space (one compiled program)."""
        x = jax.vmap(space.sample)(jax.random.split(key, n))
        return x, jax.vmap(space.contains)(x)

    draws, ok = jax.jit(draws_of, static_argnums=(0, 1))(d, 200)
    assert set(np.asarray(draws).tolist()) == {0, 1, 2, 3} and bool(ok.all())
    assert not bool(d.contains(4)) and not bool(d.contains(-1)) and not bool(d.contains(1.0))
    assert not bool(d.contains(jnp.zeros(2, jnp.int32)))
    box = spaces.Box(-1.0, jnp.array([1.0, 2.0]), (2,))
    x, ok = jax.jit(draws_of, static_argnums=(0, 1))(box, 100)
    assert bool(ok.all()) and float(x[:, 1].max()) > 1.0
    assert not bool(box.contains(jnp.array([0.0, 2.5]))) and not bool(box.contains(jnp.zeros(3)))
    assert not bool(box.contains(jnp.array([jnp.nan, 0.0])))
    assert bool(jax.jit(box.contains)(jnp.array([0.5, 0.5])))
    half = spaces.Box(0.0, None, (3,))
    assert bool(half.contains(half.sample(key))) and np.all(np.isinf(half.high))
    tree = spaces.Dict({"a": d, "b": spaces.Tuple((box, spaces.Box(None, None, (), jnp.int32)))})
    v = tree.sample(key)
    assert bool(tree.contains(v)) and not bool(tree.contains({"a": v["a"]}))
    assert tree.flat_dim == 4 + 2 + 1 and tree.flatten(v).shape == (7,)
    assert not bool(tree.contains({"a": jnp.int32(9), "b": v["b"]}))


def test_from_spec():
    assert spaces.from_spec(specs.Discrete(5)) == spaces.Discrete(5)
    b = spaces.from_spec(specs.Box((2,), jnp.float32, low=-1.0, high=[1.0, 3.0]))
    np.testing.assert_array_equal(b.low, [-1, -1])
    np.testing.assert_array_equal(b.high, [1, 3])
    tree = spaces.from_spec({"p": jax.ShapeDtypeStruct((3,), jnp.int32),
                             "f": jax.ShapeDtypeStruct((), jnp.bool_)})
    assert isinstance(tree, spaces.Dict) and tree.flat_dim == 4
    assert bool(tree.contains({"p": jnp.array([1, -5, 7]), "f": jnp.array(True)}))
    assert not bool(tree.contains({"p": jnp.array([1.0, 2.0, 3.0]), "f": jnp.array(True)}))
    mos = rl.make("mos-5x5-1t-1o").observation_space()
    assert isinstance(mos, spaces.Tree) and not isinstance(mos, (spaces.Dict, spaces.Tuple))
    with pytest.raises(TypeError, match="from_spec"):
        spaces.from_spec({"a": 3})


def test_box_actions():
    env = rl.make("lightdark", continuous=True)
    space = env.action_space()
    assert isinstance(space, spaces.Box) and space.shape == (3,)
    with pytest.raises(AttributeError, match="continuous"):
        env.num_actions
    key = jax.random.key(0)
    _, state = env.reset(key)
    with pytest.raises(ValueError, match="action"):
        env.step(key, state, jnp.array([0.0, 0.0, 2.0], jnp.float32))
    high = jnp.asarray(space.high, jnp.float32)
    got = jax.jit(env.step)(key, state, high + 5.0)
    want = env.step(key, state, high)
    np.testing.assert_array_equal(np.asarray(got[1].last_action), np.asarray(high))
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(want[0]), rtol=1e-6)
    wrapped = rl.PrevActionObservation(rl.FlattenObservation(env))
    assert wrapped.obs_size == 2 + 3 + 1
    a = space.sample(key)
    assert bool(space.contains(a))
    obs, _, *_ = wrapped.step(key, wrapped.reset(key)[1], a)
    np.testing.assert_allclose(np.asarray(obs)[2:5], np.asarray(a))
