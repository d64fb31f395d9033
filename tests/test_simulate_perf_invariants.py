"""The fast paths of the runner and the random policy give the straightforward
results.

* The early-exiting, running-sum batch runner (``make_batch_runner``) equals a
  plain Python loop over steps that follows the documented key layout, and equals
  ``vmap(run_episode)`` bit for bit, with and without terminal states.
* ``evaluate`` does not depend on the chunk size or on the number of devices.
* The random policy skips the belief draw only when ``legal_actions`` provably does
  not depend on the state, and draws uniformly over the legal actions.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pomdpjax as pj
from pomdpjax.beliefs import Histogram, Particles
from pomdpjax.envs.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT, make_tiger
from pomdpjax.models import BlackboxPOMDP, tabular_pomdp
from pomdpjax.policies import _depends_on_state, fixed_sequence_policy, legal_uniform_action, random_policy
from pomdpjax.simulate import episode_keys, evaluate, make_batch_runner, run_episode


@pytest.fixture(scope="module")
def tiger():
    return make_tiger()


def reference_episode(key, model, belief, planner, T):
    """A straightforward rollout: a Python loop of eager steps (no scan, no vmap,
    no cond), with the key layout documented in ``pomdpjax.simulate``."""
    k_state, k_belief, k_pinit, k_loop = jax.random.split(key, 4)
    streams = jax.random.split(k_loop, 3)
    state = model.init_state(k_state)
    pstate = planner.init(k_pinit, model, belief)
    done = bool(model.is_terminal(state))
    g, disc, ret = np.float32(1.0), np.float32(0.0), np.float32(0.0)
    actions, rewards, active = [], [], []
    for t in range(T):
        if done:
            actions.append(0), rewards.append(0.0), active.append(False)
        else:
            kp, ke, ku = (jax.random.fold_in(s, np.uint32(t)) for s in streams)
            a, pstate, _ = planner.plan(kp, model, belief, pstate)
            a = jnp.asarray(a, jnp.int32)
            out = model.step(ke, state, a)
            belief, pstate = planner.update(ku, model, belief, pstate, a, out.observation)
            state, r = out.next_state, np.float32(out.reward)
            disc = np.float32(disc + np.float32(g * r))
            ret = np.float32(ret + r)
            actions.append(int(a)), rewards.append(float(r)), active.append(True)
            done = bool(out.done)
        g = np.float32(g * np.float32(model.discount))
    return dict(actions=np.array(actions), rewards=np.array(rewards, np.float32),
                active=np.array(active), disc=disc, ret=ret, steps=int(sum(active)), done=done)


def terminating_model():
    """States 0 -> 1 -> 2 (terminal) under action 1; action 0 stays; rewards 1, 2."""
    T = np.zeros((2, 3, 3))
    T[0] = np.eye(3)
    T[1] = [[0, 1, 0], [0, 0, 1], [0, 0, 1]]
    O = np.full((2, 3, 2), 0.5)
    R = np.zeros((2, 3, 3))
    R[1, 0, 1], R[1, 1, 2] = 1.0, 2.0
    return tabular_pomdp(T, O, R, [1.0, 0.0, 0.0], 0.9, terminal=[False, False, True])


@pytest.mark.parametrize("case", ["tiger_random", "tiger_fixed", "terminating"])
def test_batch_runner_equals_reference_loop_and_run_episode(case, tiger):
    if case == "terminating":
        model = terminating_model()
        planner = random_policy()
    else:
        model = tiger
        planner = random_policy() if case == "tiger_random" else fixed_sequence_policy(
            [LISTEN, LISTEN, OPEN_RIGHT])
    b0 = Histogram.from_model(model)
    T, n = 8, 3
    key = jax.random.key(7)
    keys = episode_keys(key, 0, n)
    batch = make_batch_runner(model, model, b0, planner, T, per_step=True)(keys)
    single = jax.jit(jax.vmap(lambda k: run_episode(k, model, model, b0, planner, T)))(keys)
    for f in ("actions", "rewards", "active", "discounted_return", "undiscounted_return",
              "steps", "terminated"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, f)), np.asarray(getattr(single, f)),
                                      err_msg=f)
    for i in range(n):
        ref = reference_episode(jax.random.fold_in(key, i), model, b0, planner, T)
        np.testing.assert_array_equal(np.asarray(batch.actions[i]), ref["actions"])
        np.testing.assert_array_equal(np.asarray(batch.active[i]), ref["active"])
        np.testing.assert_allclose(np.asarray(batch.rewards[i]), ref["rewards"], rtol=1e-6)
        np.testing.assert_allclose(float(batch.discounted_return[i]), ref["disc"], rtol=1e-6)
        np.testing.assert_allclose(float(batch.undiscounted_return[i]), ref["ret"], rtol=1e-6)
        assert int(batch.steps[i]) == ref["steps"]
        assert bool(batch.terminated[i]) == ref["done"]
    if case == "terminating":
        # Episodes end before step T (0 -> 1 -> 2 needs two "advance" draws): the
        # early exit leaves zeros where the scan emits idle steps.
        assert np.asarray(batch.terminated).any()
        assert (np.asarray(batch.steps) < T).any()


def test_evaluate_does_not_depend_on_chunking(tiger):
    b0 = Histogram.from_model(tiger)
    planner = random_policy()
    key = jax.random.key(3)
    a = evaluate(key, tiger, tiger, b0, planner, 11, 8)            # one chunk of 11
    b = evaluate(key, tiger, tiger, b0, planner, 11, 8, chunk_size=4)  # 4 + 4 + 3 (padded)
    np.testing.assert_array_equal(a.discounted_returns, b.discounted_returns)
    np.testing.assert_array_equal(a.steps, b.steps)
    assert a.summary["chunk_size"] == 11 and b.summary["chunk_size"] == 4


def test_default_chunks_are_balanced_and_capped_by_carry_bytes():
    from pomdpjax._engine import eval_chunk_size as _chunking

    assert _chunking(10_000, None, 1, 8192) == 5000          # not 8192 + a padded 8192
    assert _chunking(10_000, None, 1, 16384) == 10_000
    assert _chunking(10_001, None, 2, 16384) == 10_002       # a multiple of the devices
    assert _chunking(7, 3, 2) == 4
    with pytest.raises(ValueError, match="chunk_size must be positive"):
        _chunking(7, -1, 1)


@pytest.mark.slow
def test_evaluate_splits_over_devices_with_identical_results():
    # Two XLA host devices need a fresh process (the flag is read when JAX starts).
    script = textwrap.dedent("""
        import json, jax, numpy as np, pomdpjax as pj
        m = pj.make("tiger"); b0 = pj.Histogram.from_model(m); key = jax.random.key(5)
        assert len(jax.local_devices()) == 2
        two = pj.evaluate(key, m, m, b0, pj.random_policy(), 9, 7, devices=jax.local_devices())
        one = pj.evaluate(key, m, m, b0, pj.random_policy(), 9, 7, devices=jax.local_devices()[:1])
        auto = pj.evaluate(key, m, m, b0, pj.random_policy(), 9, 7)  # too few to split
        print(json.dumps({"two": two.discounted_returns.tolist(), "one": one.discounted_returns.tolist(),
                          "chunk": two.summary["chunk_size"], "auto_chunk": auto.summary["chunk_size"],
                          "auto": auto.discounted_returns.tolist()}))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["two"] == res["one"] and len(res["two"]) == 9
    assert res["chunk"] == 10  # 9 rounded up to a multiple of 2 devices
    assert res["auto"] == res["one"] and res["auto_chunk"] == 9  # one device: no padding


# ----- the random policy's fast path ------------------------------------------------
def test_state_dependence_detector():
    s = jax.ShapeDtypeStruct((), jnp.int32)
    tiger = make_tiger()
    assert not _depends_on_state(tiger.legal_actions, s)
    assert _depends_on_state(lambda x: jnp.array([x == 0, x == 1]), s)
    assert _depends_on_state(lambda x: jax.lax.cond(x > 0, lambda: jnp.ones(2, bool),
                                                    lambda: jnp.zeros(2, bool)), s)
    rs = pj.make("rocksample-7-8", legal_moves_only=True)
    rs_state = jax.eval_shape(rs.init_state, jax.random.key(0))
    assert _depends_on_state(rs.legal_actions, rs_state)
    assert not _depends_on_state(pj.make("rocksample-7-8").legal_actions, rs_state)

    # Closing over a traced model parameter is still independent of the state.
    def f(p):
        assert not _depends_on_state(lambda x: jnp.stack([p > 0, p > 1]), s)
        return p

    jax.jit(f)(1.0)


def test_random_policy_uses_the_sampled_state_when_the_mask_depends_on_it():
    # In state 0 only action 0 is legal, in state 1 only action 1; the state never
    # changes and every particle is state 0, so every action must be 0.
    bb = BlackboxPOMDP(
        params=(), init_fn=lambda p, k: jnp.int32(0),
        step_fn=lambda p, k, s, a: (s, jnp.int32(0), jnp.float32(a), jnp.asarray(False)),
        num_actions=2, discount=0.9, legal_fn=lambda p, s: jnp.stack([s == 0, s == 1]))
    b0 = Particles.from_states(jnp.zeros((8,), jnp.int32))
    res = evaluate(jax.random.key(0), bb, bb, b0, random_policy(), 64, 10)
    np.testing.assert_array_equal(res.returns, 0.0)  # the reward is the action taken


@settings(max_examples=20, deadline=None)
@given(mask=st.lists(st.booleans(), min_size=1, max_size=7).filter(any))
def test_legal_uniform_action_is_uniform_over_legal_actions(mask):
    m = jnp.asarray(mask)
    n = 6000
    acts = np.asarray(jax.vmap(lambda k: legal_uniform_action(k, m))(
        jax.random.split(jax.random.key(len(mask)), n)))
    legal = np.flatnonzero(mask)
    assert np.isin(acts, legal).all()
    freq = np.bincount(acts, minlength=len(mask))[legal] / n
    # binomial s.e. of a frequency is at most sqrt(.25 / n) = 0.0065: 5 s.e.
    np.testing.assert_allclose(freq, 1.0 / len(legal), atol=5 * np.sqrt(0.25 / n))


def test_random_policy_on_tiger_is_uniform(tiger):
    b0 = Histogram.from_model(tiger)
    ep = jax.jit(jax.vmap(lambda k: run_episode(k, tiger, tiger, b0, random_policy(), 50)))(
        episode_keys(jax.random.key(1), 0, 200))
    counts = np.bincount(np.asarray(ep.actions).ravel(), minlength=3) / 10_000
    np.testing.assert_allclose(counts, 1 / 3, atol=0.02)
    assert set(np.unique(np.asarray(ep.actions))) == {LISTEN, OPEN_LEFT, OPEN_RIGHT}
