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
_picks_rows = jax.jit(jax.vmap(sampling.pick))     # one mask per draw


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
    got = np.asarray(_picks_rows(jnp.asarray(u), jnp.asarray(masks)))
    np.testing.assert_array_equal(got, want)


def test_key_uniform_of_split_keys_is_uniform():
    keys = jax.random.split(jax.random.key(3), 20000)
    u = np.asarray(jax.vmap(sampling.key_uniform)(keys))
    assert u.min() >= 0.0 and u.max() < 1.0
    hist = np.histogram(u, bins=10, range=(0, 1))[0] / len(u)
    np.testing.assert_allclose(hist, 0.1, atol=0.012)


def test_philox_matches_the_published_answers_and_jax():
    # Random123's known-answer vectors for Philox-4x32-10: (key, counter) -> output
    u = lambda *v: [jnp.uint32(x) for x in v]
    kat = [((0, 0), (0, 0, 0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
           ((0xFFFFFFFF,) * 2, (0xFFFFFFFF,) * 4, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
           ((0xA4093822, 0x299F31D0), (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
            (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1))]
    for k, x, want in kat:
        assert [int(v) for v in sampling._philox4x32(*u(*k), *u(*x))] == list(want)
    # split_pair's first key is jax.random.split's first child
    key = jax.random.key(11, impl="philox4x32")
    a, b = sampling.split_pair(key)
    np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(jax.random.split(key)[0]))
    assert not np.array_equal(jax.random.key_data(a), jax.random.key_data(b))


def test_split_pair_keys_are_independent_and_other_keys_split_as_jax_does():
    keys = jax.random.split(jax.random.key(4, impl="philox4x32"), 20000)
    a, b = jax.vmap(sampling.split_pair)(keys)
    ua = np.asarray(jax.vmap(jax.random.uniform)(a))
    ub = np.asarray(jax.vmap(jax.random.uniform)(b))
    assert abs(np.corrcoef(ua, ub)[0, 1]) < 0.03            # 4 sd at n = 20000
    np.testing.assert_allclose(np.histogram(ub, bins=10, range=(0, 1))[0] / len(ub), 0.1, atol=0.012)
    # and the same key -> the same pair
    a2, _ = jax.vmap(sampling.split_pair)(keys)
    np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(a2))
    data = lambda k: k if k.dtype == jnp.uint32 else jax.random.key_data(k)
    for key in (jax.random.key(5), jax.random.PRNGKey(5)):      # Threefry, raw uint32[2]
        for g, w in zip(sampling.split_pair(key), jax.random.split(key)):
            np.testing.assert_array_equal(data(g), data(w))
