"""The one-word draws of pomdpjax.sampling: right distribution, zero-probability
entries never drawn, same key -> same draw."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pomdpjax import sampling

_draws = jax.jit(jax.vmap(sampling.categorical, in_axes=(0, None)))
_picks = jax.jit(jax.vmap(sampling.pick, in_axes=(0, None)))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.0, 0.5, 1.0, 2.0, 7.0]), min_size=1, max_size=6)
       .filter(lambda w: sum(w) > 0), st.integers(0, 2**31 - 1))
def test_categorical_matches_probs_and_never_draws_a_zero(weights, seed):
    p = np.asarray(weights, np.float32) / np.float32(sum(weights))
    n = 4000
    idx = np.asarray(_draws(jax.random.split(jax.random.key(seed), n), jnp.asarray(p)))
    assert idx.min() >= 0 and idx.max() < len(p)
    assert np.all(p[idx] > 0), "a zero-probability entry was drawn"
    freq = np.bincount(idx, minlength=len(p)) / n
    # 5 binomial standard deviations
    np.testing.assert_allclose(freq, p, atol=5 * np.sqrt(0.25 / n))


def test_categorical_edges():
    # the last positive entry, even when u * total lands on the total
    p = jnp.asarray([0.3, 0.7, 0.0, 0.0], jnp.float32)
    idx = np.asarray(_draws(jax.random.split(jax.random.key(0), 2000), p))
    assert set(idx.tolist()) == {0, 1}
    one = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    assert set(np.asarray(_draws(jax.random.split(jax.random.key(1), 200), one)).tolist()) == {2}
    k = jax.random.key(5)
    assert int(sampling.categorical(k, p)) == int(sampling.categorical(k, p))


def test_pick_is_uniform_over_the_mask():
    mask = jnp.asarray([False, True, False, True, True])
    u = jnp.linspace(0.0, 1.0, 3000, endpoint=False)
    got = np.asarray(_picks(u, mask))
    assert set(got.tolist()) == {1, 3, 4}
    np.testing.assert_allclose(np.bincount(got, minlength=5)[[1, 3, 4]] / 3000, 1 / 3, atol=1e-3)
    assert int(sampling.pick(jnp.float32(0.999999), mask)) == 4
    assert int(sampling.pick(jnp.float32(0.5), jnp.zeros(4, bool))) == 0


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.floats(0.0, 1.0), st.integers(0, 2**31 - 1))
def test_pick_is_the_floor_u_count_th_true_entry(a, density, seed):
    # against numpy, on the packed-word path (a <= 32) and the running count above it
    rng = np.random.default_rng(seed)
    masks = rng.random((300, a)) < density
    masks[0] = False                        # no True entry: 0
    masks[1] = True
    u = rng.random(300).astype(np.float32)
    u[:4] = [0.0, 0.9999999, np.nextafter(np.float32(1), np.float32(0)), 0.5]
    want = []
    for m, x in zip(masks, u):
        on = np.flatnonzero(m)
        want.append(0 if len(on) == 0 else on[min(int(np.floor(np.float32(x) * np.float32(len(on)))), len(on) - 1)])
    got = np.asarray(jax.vmap(sampling.pick)(jnp.asarray(u), jnp.asarray(masks)))
    np.testing.assert_array_equal(got, want)


def test_key_uniform_of_split_keys_is_uniform():
    keys = jax.random.split(jax.random.key(3), 20000)
    u = np.asarray(jax.vmap(sampling.key_uniform)(keys))
    assert u.min() >= 0.0 and u.max() < 1.0
    hist = np.histogram(u, bins=10, range=(0, 1))[0] / len(u)
    np.testing.assert_allclose(hist, 0.1, atol=0.012)
