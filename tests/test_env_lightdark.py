"""LightDark: noise growth, densities against scipy, the Kalman update against its
closed form, weighted particles against a grid posterior, and the observation grid."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import pomdpjax as pj
from pomdpjax.beliefs import Gaussian, Particles, WeightedParticles
from pomdpjax.envs.lightdark import EAST, NORTH, STOP, WEST, gaussian_belief, make_lightdark


@pytest.fixture(scope="module")
def model():
    return pj.make("lightdark")


def st(x, y, stopped=0.0):
    return jnp.asarray([x, y, stopped], jnp.float32)


def test_noise_grows_with_distance_from_the_light(model):
    n = 20000
    xs = [5.0, 4.0, 3.0, 0.0, -3.0]
    stds = []
    obs_at = jax.jit(lambda keys, s: jax.vmap(lambda k: model.observe(k, s, jnp.int32(NORTH)))(keys))
    for x in xs:
        o = np.asarray(obs_at(jax.random.split(jax.random.key(int(x) + 10), n), st(x, 1.0)))
        want = np.sqrt(0.5 * (x - 5.0) ** 2 + 0.05 ** 2)                 # documented formula
        np.testing.assert_allclose(o.mean(0), [x, 1.0], atol=5 * want / np.sqrt(n))
        np.testing.assert_allclose(o.std(0), [want, want], rtol=0.03)
        np.testing.assert_allclose(model.obs_std(jnp.float32(x)), want, rtol=1e-5)
        stds.append(o.std(0).mean())
    assert np.all(np.diff(stds) > 0), stds
    # symmetric about the light
    np.testing.assert_allclose(model.obs_std(jnp.float32(7.0)), model.obs_std(jnp.float32(3.0)), rtol=1e-6)


def test_densities_against_scipy(model):
    s2 = st(1.5, -0.5)
    o = jnp.asarray([2.0, 0.3])
    sd = np.sqrt(0.5 * 3.5 ** 2 + 0.05 ** 2)
    want = stats.norm.logpdf(2.0, 1.5, sd) + stats.norm.logpdf(0.3, -0.5, sd)
    np.testing.assert_allclose(model.obs_log_prob(o, s2, NORTH), want, rtol=1e-5)
    s = st(1.0, 1.0)
    nxt = st(2.05, 0.9)
    want = stats.multivariate_normal.logpdf([2.05, 0.9], [2.0, 1.0], 0.01 * np.eye(2))
    np.testing.assert_allclose(model.transition_log_prob(nxt, s, EAST), want, rtol=1e-4)
    assert model.transition_log_prob(st(2.05, 0.9, 1.0), s, EAST) == -np.inf   # stopped flag is exact
    stop = st(1.0, 1.0, 1.0)
    assert float(model.transition_log_prob(stop, stop, WEST)) == 0.0
    assert float(model.transition_log_prob(st(0.0, 1.0, 1.0), stop, WEST)) == -np.inf
    np.testing.assert_allclose(model.init_log_prob(st(2.0, 2.0)),
                               stats.multivariate_normal.logpdf([2, 2], [2, 2], np.eye(2)), rtol=1e-5)


def test_moves_stop_and_rewards(model):
    k = jax.random.key(0)
    out = model.step(k, st(1.0, 1.0), jnp.int32(EAST))
    np.testing.assert_allclose(out.next_state[:2], [2.0, 1.0], atol=0.5)
    assert float(out.reward) == -1.0 and not bool(out.done)
    out = model.step(k, st(0.5, -0.5), jnp.int32(STOP))         # within radius 1 of the goal
    assert float(out.reward) == 10.0 and bool(out.done) and float(out.next_state[2]) == 1.0
    frozen = model.step(k, out.next_state, jnp.int32(NORTH))
    assert float(frozen.reward) == 0.0 and bool(frozen.done)
    np.testing.assert_array_equal(frozen.next_state, out.next_state)
    out = model.step(k, st(1.0, 1.0), jnp.int32(STOP))          # sqrt(2) > 1
    assert float(out.reward) == -10.0 and bool(out.done)


def test_kalman_update_matches_closed_form(model):
    """Prior N((2, 2), I), move east, observe o: per axis, P = 1 + q², R = var(3),
    posterior mean = mu + P / (P + R) (o - mu), variance = P R / (P + R)."""
    b = gaussian_belief(model)
    o = jnp.asarray([3.4, 1.1])
    b2 = b.update(None, model, jnp.int32(EAST), o)
    P = 1.0 + 0.1 ** 2
    R = 0.5 * (3.0 - 5.0) ** 2 + 0.05 ** 2
    g = P / (P + R)
    np.testing.assert_allclose(b2.mean, [3.0 + g * 0.4, 2.0 + g * (1.1 - 2.0), 0.0], atol=1e-5)
    np.testing.assert_allclose(b2.cov, np.diag([P * R / (P + R)] * 2 + [0.0]), atol=1e-5)
    # near the light the same observation noise is far smaller: the belief collapses
    at_light = Gaussian.create([4.0, 2.0, 0.0], np.diag([1.0, 1.0, 0.0]))
    b3 = at_light.update(None, model, jnp.int32(EAST), jnp.asarray([5.1, 2.0]))
    assert float(b3.cov[0, 0]) < 0.01 < float(b2.cov[0, 0])
    assert np.isfinite(float(b3.log_evidence))


def test_weighted_particles_match_grid_posterior(model):
    """One update from N((2, 2), I) after EAST and o = (4, 1): the weighted-particle
    posterior mean (N = 40000) is within 0.05 of a numerical grid posterior."""
    o = np.array([4.0, 1.0])
    # independent grid posterior over s' ~ N((3, 2), (1 + q²) I) times the likelihood
    g = np.linspace(-4, 9, 521)
    X, Y = np.meshgrid(g, g, indexing="ij")
    prior = stats.norm.logpdf(X, 3.0, np.sqrt(1.01)) + stats.norm.logpdf(Y, 2.0, np.sqrt(1.01))
    sd = np.sqrt(0.5 * (X - 5.0) ** 2 + 0.05 ** 2)
    lik = stats.norm.logpdf(o[0], X, sd) + stats.norm.logpdf(o[1], Y, sd)
    w = np.exp(prior + lik - (prior + lik).max())
    w /= w.sum()
    want = np.array([(w * X).sum(), (w * Y).sum()])

    b = WeightedParticles.from_model(jax.random.key(0), model, 40000, resample_threshold=0.0)
    b2 = jax.jit(lambda b: b.update(jax.random.key(1), model, jnp.int32(EAST), jnp.asarray(o)))(b)
    got = np.asarray(b2.mean())[:2]
    np.testing.assert_allclose(got, want, atol=0.05)
    assert np.isfinite(float(b2.log_evidence))


def test_obs_key_grid(model):
    k = model.obs_key(jnp.asarray([0.5, -0.5]))
    assert k.dtype == jnp.int32 and int(k) == 10 * 20 + 9
    assert int(model.obs_key(jnp.asarray([100.0, -100.0]))) == 19 * 20 + 0      # clipped to the border
    assert int(model.obs_key(jnp.asarray([-10.0, -10.0]))) == 0
    assert model.num_obs_keys == 400
    fine = make_lightdark(obs_cell=0.5, obs_bound=2.0)
    assert int(fine.obs_key(jnp.asarray([0.1, 0.6]))) == 4 * 8 + 5 and fine.num_obs_keys == 64
    # rejection particles run on the keys
    b = Particles.from_model(jax.random.key(0), model, 500)
    b2 = jax.jit(lambda b: b.update(jax.random.key(1), model, jnp.int32(EAST), jnp.asarray([3.2, 2.1])))(b)
    assert np.all(np.isfinite(np.asarray(b2.states)))


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"transition_std must be > 0, got 0"):
        make_lightdark(transition_std=0)
    with pytest.raises(ValueError, match=r"goal must have shape \[2\]"):
        make_lightdark(goal=(0.0, 0.0, 1.0))


def test_make_lightdark_traces_for_a_batch_of_models():
    batch = jax.vmap(lambda x: make_lightdark(light_x=x, init_std=0.5 * x))(jnp.array([4.0, 5.0]))
    assert batch.light_x.shape == (2,) and batch.init_cov.shape == (2, 2, 2)
    np.testing.assert_allclose(batch.init_cov[:, 0, 0], [4.0, 6.25])
    std = jax.vmap(lambda m: m.obs_std(jnp.float32(5.0)))(batch)
    np.testing.assert_allclose(std, [np.sqrt(0.5 + 0.05 ** 2), 0.05], rtol=1e-5)
    with pytest.raises(ValueError, match="min_std must be > 0"):
        make_lightdark(min_std=0.0)
    with pytest.raises(ValueError, match="discount must be in"):
        pj.pytree.replace(make_lightdark(), discount=1.5)
