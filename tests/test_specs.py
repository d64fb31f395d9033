"""Action and observation specs: Discrete and Box, continuous-action models, planners' guard."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pomdpjax.beliefs import Particles
from pomdpjax.envs.lightdark import gaussian_belief, make_lightdark
from pomdpjax.envs.tiger import make_tiger
from pomdpjax.models import (POMDP, BlackboxPOMDP, Box, Discrete, LinearGaussianPOMDP, check_action,
                             check_compatible, get_action_spec, get_observation_spec,
                             require_discrete, tabular_pomdp)
from pomdpjax.models.protocol import cast_action
from pomdpjax.pytree import pytree_dataclass


@pytest.fixture(scope="module")
def cld():
    return make_lightdark(continuous=True, max_move=1.5)


def box_lgp():
    one = jnp.eye(1)
    return LinearGaussianPOMDP(A=one, B=2.0 * one, C=one, Q=0.01 * one, Rn=0.1 * one,
                               init_mean=jnp.zeros(1), init_cov=one, goal=jnp.ones(1),
                               action_box=Box((1,), jnp.float32, -1.0, 1.0))


# ----- the spec types ---------------------------------------------------------------------
def test_check_action_on_a_discrete_spec():
    spec = Discrete(3)
    check_action(2, spec)
    check_action(jnp.array([0, 1, 2]), spec)
    check_action(1, 3)                                       # an int means Discrete(int)
    with pytest.raises(ValueError, match=r"action=3 is out of range: expected an integer in \[0, 3\)"):
        check_action(3, spec)
    with pytest.raises(ValueError, match=r"action=-1 at index \(1,\) is out of range"):
        check_action(np.array([0, -1]), spec)
    with pytest.raises(TypeError, match=r"action must be an integer in \[0, 3\), got dtype float"):
        check_action(1.7, spec)
    with pytest.raises(ValueError, match="n must be a positive int"):
        Discrete(0)
    assert bool(spec.contains(2)) and not bool(jax.jit(spec.contains)(5))
    assert spec.cast(2.0).dtype == jnp.int32


def test_check_action_on_a_box_spec():
    spec = Box((2,), jnp.float32, low=-1.0, high=(1.0, 2.0))
    check_action(jnp.array([0.5, 1.5]), spec)
    check_action(np.zeros((4, 2)), spec)                     # leading batch axes
    with pytest.raises(ValueError, match=r"action\[1\] = 2.5 is above high = 2"):
        check_action(jnp.array([0.0, 2.5]), spec)
    with pytest.raises(ValueError, match=r"action\[0\] = -3 is below low = -1"):
        check_action(jnp.array([-3.0, 0.0]), spec)
    with pytest.raises(ValueError, match=r"must be a float array of shape \(2,\).*got shape \(3,\)"):
        check_action(jnp.zeros(3), spec)
    with pytest.raises(TypeError, match=r"must be a float array of shape \(2,\) \(continuous action\), got dtype int32"):
        check_action(jnp.array([0, 1]), spec)
    with pytest.raises(ValueError, match="holds NaN"):
        check_action(jnp.array([jnp.nan, 0.0]), spec)
    with pytest.raises(ValueError, match="shape"):   # static shapes are checked under jit too
        jax.jit(lambda a: check_action(a, spec))(jnp.zeros(3))
    jax.jit(lambda a: check_action(a, spec))(jnp.full(2, 9.0))   # values: not under jit
    np.testing.assert_array_equal(jax.jit(spec.contains)(jnp.array([[0.0, 0.0], [0.0, 3.0]])), [True, False])
    assert hash(spec) == hash(Box((2,), jnp.float32, -1.0, (1.0, 2.0)))
    with pytest.raises(ValueError, match="low must be <= high"):
        Box((2,), jnp.float32, 1.0, 0.0)
    with pytest.raises(TypeError, match="floating dtype"):
        Box((2,), jnp.int32)
    np.testing.assert_array_equal(Box((2,), low=0.5).zeros(), [0.5, 0.5])


def test_default_specs_of_the_model_kinds():
    tiger = make_tiger()
    assert tiger.action_spec == Discrete(3) and tiger.observation_spec == Discrete(2)
    tab = tabular_pomdp(np.tile(np.eye(2), (2, 1, 1)), np.full((2, 2, 3), 1 / 3), np.zeros((2, 2)),
                        [0.5, 0.5], 0.9)
    assert tab.action_spec == Discrete(2) and tab.observation_spec == Discrete(3)
    bb = BlackboxPOMDP(None, lambda p, k: jnp.zeros(2),
                       lambda p, k, s, a: (s, jnp.stack([s, s]), 0.0, False), 4, 0.9)
    obs = bb.observation_spec
    assert bb.action_spec == Discrete(4)
    assert obs.shape == (2, 2) and obs.dtype == jnp.float32
    ld = make_lightdark()
    assert ld.action_spec == Discrete(5) and ld.observation_spec == Box((2,), jnp.float32)

    @pytree_dataclass
    class Coin(POMDP):                 # a user model: specs come from the protocol's defaults
        bias: jax.Array
        num_actions = 2
        discount = 0.9

        def init_state(self, key):
            return jnp.int32(0)

        def transition(self, key, s, a):
            return s

        def observe(self, key, s, a):
            return {"heads": jax.random.bernoulli(key, self.bias), "noise": jnp.zeros(3)}

    coin = Coin(jnp.float32(0.5))
    spec = coin.observation_spec
    assert coin.action_spec == Discrete(2)
    assert spec["heads"].dtype == jnp.bool_ and spec["noise"].shape == (3,)
    assert get_observation_spec(coin) == spec and get_action_spec(coin) == Discrete(2)


def test_require_discrete_guards_tree_planners(cld):
    assert require_discrete(make_tiger(), "pouct") == 3
    with pytest.raises(TypeError, match=r"pouct needs a model with a finite action set \(Discrete\), "
                                        r"but LightDark has action_spec Box"):
        require_discrete(cld, "pouct")
    with pytest.raises(TypeError, match="pomcp needs a model with a finite action set"):
        require_discrete(box_lgp(), "pomcp")


def test_check_compatible_compares_action_and_observation_specs(cld):
    ld = make_lightdark()
    check_compatible(ld, ld)
    with pytest.raises(ValueError, match="action_spec"):
        check_compatible(ld, cld)
    with pytest.raises(ValueError, match="observation_spec"):
        check_compatible(make_tiger(), tabular_pomdp(
            np.tile(np.eye(2), (3, 1, 1)), np.full((3, 2, 3), 1 / 3), np.zeros((3, 2)), [0.5, 0.5], 0.9))


# ----- continuous actions -----------------------------------------------------------------
def test_box_lightdark_steps_and_transitions_with_float_actions(cld):
    key = jax.random.key(0)
    s = jnp.array([1.0, 2.0, 0.0])
    spec = cld.action_spec
    assert spec == Box((3,), jnp.float32, (-1.5, -1.5, 0.0), (1.5, 1.5, 1.0))
    with pytest.raises(AttributeError, match="no num_actions"):
        cld.num_actions
    a = jnp.array([0.5, -1.25, 0.0])
    np.testing.assert_allclose(cld.transition_mean(s, a), [1.5, 0.75, 0.0], rtol=1e-6)
    out = cld.step(key, s, a)
    assert out.next_state.shape == (3,) and out.observation.shape == (2,)
    assert float(out.reward) == pytest.approx(-(0.5 ** 2 + 1.25 ** 2))
    assert not bool(out.done)
    stop = cld.step(key, jnp.array([0.2, 0.1, 0.0]), jnp.array([0.0, 0.0, 1.0]))
    assert bool(stop.done) and float(stop.reward) == 10.0
    with pytest.raises(ValueError, match=r"action\[0\] = 2 is above high = 1.5"):
        cld.transition(key, s, jnp.array([2.0, 0.0, 0.0]))
    with pytest.raises(TypeError, match="continuous action"):
        cld.step(key, s, 2)
    # under jit a move outside the box is clipped to it
    far = jax.jit(cld.transition_mean)(s, jnp.array([9.0, 0.0, 0.0]))
    np.testing.assert_allclose(far, [2.5, 2.0, 0.0])
    # the discrete default is unchanged
    ld = make_lightdark()
    np.testing.assert_allclose(ld.transition_mean(s, 2), [2.0, 2.0, 0.0])


def test_beliefs_update_with_continuous_actions(cld):
    key = jax.random.key(3)
    a = jnp.array([-1.0, -1.0, 0.0])
    g = jax.jit(lambda b, o: b.update(key, cld, a, o))(gaussian_belief(cld), jnp.array([1.0, 1.0]))
    assert np.all(np.isfinite(np.asarray(g.mean))) and float(g.mean[0]) < 2.0
    # Particles step every particle with the action in the spec's dtype, not int32
    assert cast_action(cld, [0.5, 0.0, 0.0]).dtype == jnp.float32
    assert cast_action(make_tiger(), 1.0).dtype == jnp.int32
    with pytest.raises(ValueError, match=r"action\[0\] = -2 is below low = -1.5"):
        Particles.from_states(jnp.zeros((4, 3))).update(key, cld, jnp.array([-2.0, 0.0, 0.0]), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"action\[2\] = 2 is above high = 1"):
        gaussian_belief(cld).update(key, cld, jnp.array([0.0, 0.0, 2.0]), jnp.zeros(2))


def test_grad_of_a_one_step_reward_with_respect_to_a_continuous_action(cld):
    key = jax.random.key(1)
    s = jnp.array([1.0, 2.0, 0.0])
    d = jnp.array([0.3, -0.7, 0.0])
    g = jax.jit(jax.grad(lambda a: cld.step(key, s, a).reward))(d)
    np.testing.assert_allclose(g, -2.0 * float(cld.step_cost) * d, rtol=1e-5)
    m = box_lgp()
    x0 = jnp.zeros(1)

    def reward(a):
        out = m.step(key, x0, a)
        return out.reward, out.next_state

    ga, s1 = jax.jit(jax.grad(reward, has_aux=True))(jnp.array([0.4]))
    # r = -(s' - goal)^2 with s' = s + 2 a + w: dr/da = -2 (s' - goal) * 2
    np.testing.assert_allclose(ga, -4.0 * (s1 - 1.0), rtol=1e-5)


def test_grad_of_a_discounted_return_with_respect_to_an_action_sequence(cld):
    keys = jax.random.split(jax.random.key(2), 5)

    def ret(actions):
        def body(c, x):
            s, disc = c
            k, a = x
            out = cld.step(k, s, a)
            return (out.next_state, disc * cld.discount), disc * out.reward

        _, rs = jax.lax.scan(body, (jnp.array([1.0, 1.0, 0.0]), jnp.float32(1.0)), (keys, actions))
        return rs.sum()

    moves = jnp.tile(jnp.array([0.5, -0.5, 0.0]), (5, 1))
    g = jax.jit(jax.grad(ret))(moves)
    want = -2.0 * float(cld.step_cost) * moves * (cld.discount ** jnp.arange(5))[:, None]
    np.testing.assert_allclose(g, want, rtol=1e-5)
