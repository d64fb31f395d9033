"""Cheap discrete draws for hot loops: one 32-bit random word per draw.

Why this module: under ``vmap``, ``jax.random.categorical`` spends one Gumbel draw
per category and JAX's ``random_bits`` for a shape ``(n,)`` costs several times a
scalar draw (measured on these CPUs: a ``uniform(key, (3,))`` about 34 ns per lane
against 1.7 ns for a scalar ``uniform(key)``). Models step inside tree-search and
rollout loops millions of times, so their draws use these instead:

* :func:`categorical` draws an index from a probability vector by the inverse CDF
  of one uniform (the same distribution as ``jax.random.categorical(key,
  log(probs))``; a zero-probability entry is never drawn);
* :func:`pick` takes the ``floor(u * count)``-th ``True`` entry of a mask (a
  uniform draw over the legal actions from one uniform ``u``), for up to 32
  entries in the bits of one word;
* :func:`key_uniform` reads a uniform number straight from a *derived* key's bits;
* :func:`split_pair` splits a Philox key in two with one evaluation of its
  bijection, not two.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["categorical", "pick", "key_uniform", "split_pair", "running_count", "prefix_sum"]


def categorical(key: jax.Array, probs: jax.Array) -> jax.Array:
    """int32 index drawn with probability ``probs[i]`` (float[n], summing to 1 up
    to rounding: the draw is scaled by the actual total).

    One uniform ``u``; the index is the number of prefix sums ``<= u * total``, so
    an entry of probability 0 (equal neighbouring prefix sums) is never chosen.
    The result is clamped to the last entry of positive probability (float
    rounding can put ``u * total`` on the total itself).
    """
    p = jnp.asarray(probs, jnp.float32)
    c = prefix_sum(p)
    v = jax.random.uniform(key) * c[..., -1]
    i = jnp.sum(c <= v, axis=-1)
    last = p.shape[-1] - 1 - jnp.argmax(p[..., ::-1] > 0, axis=-1)
    return jnp.minimum(i, last).astype(jnp.int32)


def pick(u: jax.Array, mask: jax.Array) -> jax.Array:
    """int32: the ``floor(u * count)``-th ``True`` entry of ``mask`` (bool[A]),
    counting from 0, for ``u`` in [0, 1); uniform over the ``True`` entries when
    ``u`` is uniform (bias from float resolution below ``2^-23`` per entry). With no
    ``True`` entry it returns 0.

    For ``A <= 32`` the mask is packed into one uint32 word and the entry found by
    a binary search on population counts (:func:`_pick_word`); above that by a
    running count. Both give the same index for the same ``u`` and mask.
    """
    mask = jnp.asarray(mask, bool)
    if mask.shape[-1] <= 32:
        return _pick_word(u, mask)
    count = mask.sum()
    k = jnp.minimum(jnp.floor(u * count).astype(jnp.int32), count - 1)
    # the k-th True entry: the first index whose running count exceeds k
    return jnp.argmax(running_count(mask) > k).astype(jnp.int32)


def _pick_word(u: jax.Array, mask: jax.Array) -> jax.Array:
    """:func:`pick` for bool[A], ``A <= 32``, in scalar integer code.

    Entry ``j`` of the mask is bit ``j`` of a word ``m``; ``count = popcount(m)``;
    the ``k``-th set bit is the least ``p`` with ``popcount(m & (2^(p+1) - 1)) > k``,
    found in ``ceil(log2 A)`` halving steps. Why: under ``vmap`` the running count
    of :func:`prefix_sum` became ``A - 1`` kernels of its own (XLA does not fuse
    the partial sums, each read by the next and by the ``argmax``), 40% of a
    batched RockSample rollout step (13 actions); this is one.

    The result passes through an ``argmax`` over ``arange(A) == p``, a reduction,
    so XLA computes the index once and stores it: an element-wise result is fused
    into each consumer and recomputed for every element it writes (the search's
    ``[depth, 4]`` path record recomputed it 124 times per simulation step, and
    the batched search ran several times slower). With many actions
    (RockSample's 13) the batched search is faster this way than with a running
    count; with few (Tiger's 3) and at batch 1 the two are level.
    """
    a = mask.shape[-1]
    m = jnp.uint32(0)
    for j in range(a):
        m = m | (mask[j].astype(jnp.uint32) << j)
    count = jax.lax.population_count(m).astype(jnp.int32)
    k = jnp.minimum(jnp.floor(u * count).astype(jnp.int32), count - 1)
    lo, hi = jnp.int32(0), jnp.int32(a - 1)         # invariant: the answer is in [lo, hi]
    for _ in range((a - 1).bit_length()):
        mid = (lo + hi) // 2
        upto = m & (jnp.uint32(0xFFFFFFFF) >> (31 - mid).astype(jnp.uint32))   # bits 0..mid
        ok = jax.lax.population_count(upto).astype(jnp.int32) > k
        hi = jnp.where(ok, mid, hi)
        lo = jnp.where(ok, lo, mid + 1)
    return jnp.argmax(jnp.arange(a, dtype=jnp.int32) == lo).astype(jnp.int32)


def running_count(mask: jax.Array) -> jax.Array:
    """int32[n]: ``cumsum(mask)`` of a bool[n] mask (:func:`prefix_sum`)."""
    return prefix_sum(jnp.asarray(mask).astype(jnp.int32))


def prefix_sum(x: jax.Array) -> jax.Array:
    """``cumsum`` over the last axis (same dtype).

    For ``n <= 64`` as ``n - 1`` unrolled additions: XLA lowers ``cumsum`` to a
    ``reduce-window``, which on CPU under ``vmap`` cost about 28 ns per lane over
    RockSample's 13 actions (16 µs a call at batch 500), against 0.3 ns unrolled
    in isolation; a triangular masked sum (30 ns), a matrix product (11 ns) and
    ``associative_scan`` (8 ns) were measured too. Inside a batched search the
    partial sums, each read by the next and by the consumer, became ``n - 1``
    kernels of their own, which is why :func:`pick` packs its mask into a word.
    """
    x = jnp.asarray(x)
    n = x.shape[-1]
    if n > 64:
        return jnp.cumsum(x, axis=-1)
    out = [x[..., 0]]
    for j in range(1, n):
        out.append(out[-1] + x[..., j])
    return jnp.stack(out, axis=-1)


def key_uniform(key: jax.Array) -> jax.Array:
    """float32 in [0, 1) from the first 24 bits of ``key``'s data.

    Only for a key that came out of ``jax.random.split``, ``fold_in`` or
    :func:`split_pair`: its data is then the output of the key's bijection,
    uniform bits, so reading them is a uniform draw at no cost. Not for
    ``jax.random.key(seed)``, whose data is the seed itself.
    """
    bits = jax.random.key_data(key).reshape((-1,))[0]
    return (bits >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


# Philox-4x32-10 (Salmon et al., "Parallel random numbers: as easy as 1, 2, 3",
# SC 2011): multipliers and Weyl key increments of the paper
_PHILOX_M = (0xD2511F53, 0xCD9E8D57)
_PHILOX_W = (0x9E3779B9, 0xBB67AE85)


def _philox4x32(k0, k1, x0, x1, x2, x3):
    """The Philox-4x32 bijection with 10 rounds: uint32 key words ``(k0, k1)`` and
    counter words ``x0..x3`` to four uint32 output words."""
    m0, m1 = jnp.uint32(_PHILOX_M[0]), jnp.uint32(_PHILOX_M[1])
    for r in range(10):
        if r:
            k0, k1 = k0 + jnp.uint32(_PHILOX_W[0]), k1 + jnp.uint32(_PHILOX_W[1])
        hi0, lo0 = jax.lax.mulhi(m0, x0), m0 * x0
        hi1, lo1 = jax.lax.mulhi(m1, x2), m1 * x2
        x0, x1, x2, x3 = hi1 ^ x1 ^ k0, lo1, hi0 ^ x3 ^ k1, lo0
    return x0, x1, x2, x3


def split_pair(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two independent keys from ``key`` (a scalar typed key), like
    ``jax.random.split(key)``.

    For a Philox-4x32 key (the key tree search runs on,
    :func:`pomdpjax.solvers.tree.search_key`) both come from *one* evaluation of
    the Philox bijection at counter 0: its four output words, two per key.
    ``jax.random.split`` evaluates it once per child and keeps two words of each,
    so this is half the work; any other key (Threefry, a raw ``uint32[2]``, an
    array of keys) goes to ``jax.random.split`` unchanged. Why: a tree-search step
    splits its key and the model's ``step`` splits it again, so halving the
    split's work speeds the batched search by about a tenth. The words are the same as ``jax.random.split``'s first child
    (words 0, 1 at counter 0) and two more: independent of each other, and of
    any draw keyed by either child.
    """
    if (key.shape != () or not jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
            or str(jax.random.key_impl(key)) != "philox4x32"):
        a, b = jax.random.split(key)
        return a, b
    d = jax.random.key_data(key)
    z = jnp.uint32(0)
    o0, o1, o2, o3 = _philox4x32(d[0], d[1], z, z, z, z)
    wrap = lambda u, v: jax.random.wrap_key_data(jnp.stack([u, v]), impl="philox4x32")
    return wrap(o0, o1), wrap(o2, o3)
