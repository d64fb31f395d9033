"""PBVI's storage: the padded vector set, its deduplication and the archive of
every vector built (host), and the device buffers of the belief set and its
supports, updated in place from sweep to sweep."""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import device_array


def capacity(n: int, minimum: int = 32) -> int:
    return max(minimum, 1 << (int(n) - 1).bit_length())


def pad_set(alphas: np.ndarray, actions: np.ndarray, cap: int) -> tuple[jax.Array, jax.Array]:
    """The set padded to ``cap`` rows with copies of its first vector (a copy
    changes no max, so the kernels need no mask), on the device: float32[cap, S]
    and int32[cap], uploaded once for every kernel that takes it."""
    n = alphas.shape[0]
    return (device_array(np.concatenate([alphas, np.repeat(alphas[:1], cap - n, 0)]), np.float32),
            device_array(np.concatenate([actions, np.repeat(actions[:1], cap - n)]), np.int32))


FINGERPRINT = 64             # entries per row in a vector's fingerprint


def fingerprints(alphas: np.ndarray) -> np.ndarray:
    """A short key per row (a void-dtype array [N], hashable through ``.tobytes()``
    and sortable by ``np.unique``): the bytes of ``FINGERPRINT`` evenly spaced
    entries, ``-0.0`` folded into ``0.0``. Equal rows have equal keys; rows with
    equal keys are compared whole, so the keys only narrow the search. Keying rows
    by all their bytes copies each row, which for long rows (RockSample_7_8's
    12,800 entries) costs more than the rest of the dedupe."""
    N, S = alphas.shape
    cols = np.unique(np.linspace(0, S - 1, min(S, FINGERPRINT)).astype(np.int64))
    fp = np.ascontiguousarray(alphas[:, cols] + np.float32(0.0))
    return fp.view(np.dtype((np.void, fp.dtype.itemsize * cols.size))).reshape(N)


def distinct_in_group(alphas: np.ndarray, members: np.ndarray) -> list[int]:
    """The rows of ``members`` (indices, ascending) that repeat no earlier member
    (the rare groups whose fingerprints agree while their rows differ)."""
    kept: list[int] = []
    rest = members
    while rest.size:
        kept.append(int(rest[0]))
        rest = rest[1:][~np.all(alphas[rest[1:]] == alphas[rest[0]], axis=1)]
    return kept


def dedupe(alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``alphas`` without exact repeats (first occurrences, in order;
    ``-0.0 == 0.0``, the vectors being finite).

    Rows are grouped by :func:`fingerprints` (``np.unique`` of the short keys)
    and each row of a group is compared with its group's first row in one array
    comparison; only rows that differ from it while sharing its key are compared
    one by one. A row sort (``np.unique(axis=0)``) is far slower on long rows such
    as RockSample_7_8's, and comparing rows pairwise in Python is slow where a
    batch holds many copies, as on TagAvoid, whose trajectory backups return
    hundreds of copies of row 0: grouping by key and comparing in whole arrays
    suits both, the many short repeats of TagAvoid most (on RockSample_7_8,
    whose rows are few and long, it is about level with the pairwise loop)."""
    N = alphas.shape[0]
    if N == 0:
        return alphas, actions
    _, first, inv = np.unique(fingerprints(alphas), return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    lead = first[inv]                                   # each row's group's first row
    later = np.flatnonzero(lead != np.arange(N))
    # each row against its group's first row: a large group's rows against that
    # row broadcast (gathering a copy of the long first row for each member is
    # several times slower on RockSample_7_8), the rest in one comparison (a call
    # per group costs more for TagAvoid's hundreds of pairs)
    leads, sizes = np.unique(lead[later], return_counts=True)
    big = np.isin(lead[later], leads[sizes >= 8])
    same = np.zeros(later.size, bool)
    for g in leads[sizes >= 8]:
        at = np.flatnonzero(lead[later] == g)
        same[at] = np.all(alphas[later[at]] == alphas[g], axis=1)
    rest = later[~big]
    same[~big] = np.all(alphas[rest] == alphas[lead[rest]], axis=1)
    keep = np.zeros(N, bool)
    keep[first] = True
    odd = later[~same]                                  # same key, another row
    for g in np.unique(inv[odd]):
        members = np.flatnonzero(inv == g)              # ascending; the first is kept
        for i in distinct_in_group(alphas, members)[1:]:
            keep[i] = True
    idx = np.flatnonzero(keep)
    return alphas[idx], actions[idx]


class VectorArchive:
    """Every distinct vector a run builds, with its action (host memory).

    Each vector a backup builds is ``R_a + g sum_o g_{a,o}`` of vectors that are in
    the archive already (or is a blind policy's fixed point), so it is at most
    ``H V`` of the archive's value function ``V`` at every belief, and so is their
    maximum: ``V <= H V`` everywhere (uniform improvability). The greedy policy of
    such a ``V`` earns at least ``V(b)`` from every belief ``b``, and ``V`` is at
    least the sweeps' lower bound, whose set is a subset. Perseus's own set keeps
    only the vectors that win somewhere on the belief set, and off the set its
    greedy choice can earn less than the bound (on RockSample_7_8 its mean
    return falls below the bound by more than its standard error).

    Rows are indexed by fingerprint; an added batch is deduplicated
    (:func:`dedupe`), looked up by key, and compared with the rows found in one
    array comparison. Each batch's new rows are kept as one block (a growing
    array would copy every row, 12,800 entries each on RockSample_7_8, at every
    doubling)."""

    def __init__(self) -> None:
        self._index: dict[bytes, list[int]] = {}
        self._rows: list[np.ndarray] = []       # views into each batch's block
        self._acts: list[int] = []

    def add(self, alphas: np.ndarray, actions: np.ndarray, distinct: bool = False) -> None:
        """Adds the rows not held yet (``distinct``: the caller's rows repeat
        none of their own, as :func:`dedupe`'s output, so they are not
        deduplicated again)."""
        alphas = np.asarray(alphas, np.float32)
        actions = np.asarray(actions).reshape(-1)
        if not distinct:
            alphas, actions = dedupe(alphas, actions)
        keys = [k.tobytes() for k in fingerprints(alphas)]
        found = [self._index.get(k) for k in keys]
        hit = np.asarray([i for i, f in enumerate(found) if f is not None], np.int64)
        same = np.zeros(len(keys), bool)
        if hit.size:
            held = np.stack([self._rows[found[i][0]] for i in hit])
            same[hit] = np.all(held == alphas[hit], axis=1)
            for i in hit[~same[hit]]:                  # same key as another row
                same[i] = any(np.array_equal(self._rows[j], alphas[i]) for j in found[i][1:])
        new = np.flatnonzero(~same)
        block = alphas[new]
        for j, i in enumerate(new):
            self._index.setdefault(keys[i], []).append(len(self._rows))
            self._rows.append(block[j])
            self._acts.append(int(actions[i]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.stack(self._rows), np.asarray(self._acts, np.int32)


@partial(jax.jit, donate_argnums=0)
def put_beliefs(buf: jax.Array, dst: jax.Array, src: jax.Array, src_idx: jax.Array) -> jax.Array:
    """``buf`` with the rows ``src[src_idx]`` (``src`` float32[..., S] as rows,
    ``d K + k`` for [H, K, S]), each divided by its sum, written at
    ``dst`` (indices past the end are dropped), in place (the buffer is donated)."""
    rows = src.reshape(-1, src.shape[-1])[src_idx]
    return buf.at[dst].set(rows / jnp.sum(rows, axis=1, keepdims=True), mode="drop")


def belief_buffer(buf: jax.Array | None, n_dev: int, pending: list, b0: np.ndarray,
                  cap: int) -> tuple[jax.Array, int]:
    """The sweep's belief buffer float32[cap, S] on device: ``b0``, the beliefs,
    then copies of ``b0``, and the number of beliefs in it (``b0`` counted; a
    new buffer, ``buf`` None, holds ``b0`` alone).

    ``pending``: the beliefs added since the last call, as ``(src, rows)``
    pairs (float32[..., S] on device, int[n] of its rows), in order; each row is
    normalised and written in place after the last, in one update per pair
    (padded to a power of two at least ``src``'s row count and 64, so the update
    compiles once per source shape). The list is emptied. The beliefs stay on the device: the
    expansion's float32[H, K, S] trajectories are written straight from its
    output, so a sweep neither rebuilds and uploads the whole buffer (1,600 x
    12,800 floats on RockSample_7_8) nor copies each expansion's new beliefs to
    the host, one array per belief, and back; both are a visible share of a
    short run on a model with long beliefs."""
    if buf is not None and buf.shape[0] != cap:
        raise ValueError(f"the belief buffer has {buf.shape[0]} rows, expected {cap}")
    if buf is None:
        # copies of b0 made on device, then the beliefs written in: uploading the
        # whole buffer would copy every row (1,600 x 12,800 floats on RockSample_7_8)
        buf, n_dev = broadcast_rows(device_array(b0, np.float32), cap), 1
    for src, rows in pending:
        rows = np.asarray(rows, np.int64)
        if rows.size == 0:
            continue
        # as wide as ``src`` has rows: one width per source shape, so one program
        dst = new_rows(n_dev, n_dev + rows.size, cap, int(np.prod(src.shape[:-1])))
        at = np.zeros(dst.shape[0], np.int32)
        at[:rows.size] = rows
        buf = put_beliefs(buf, device_array(dst, dst.dtype), src, device_array(at, np.int32))
        n_dev += rows.size
    pending.clear()
    return buf, n_dev


@partial(jax.jit, static_argnames=("n", "S"))
def zero_rows(n: int, S: int) -> tuple[jax.Array, jax.Array]:
    """``(float32[n, S], int32[n])`` zeros, made on device (one program; an
    upload from the host would copy every row)."""
    return jnp.zeros((n, S), jnp.float32), jnp.zeros((n,), jnp.int32)


@partial(jax.jit, static_argnames=("n",))
def broadcast_rows(row: jax.Array, n: int) -> jax.Array:
    """float32[n, S]: ``n`` copies of ``row``."""
    return jnp.broadcast_to(row, (n,) + row.shape)


def new_rows(n_old: int, n_new: int, cap: int, minimum: int = 64) -> np.ndarray:
    """int32[W]: the rows ``n_old:n_new``, padded with ``cap`` (past the end:
    dropped) to a power-of-two count of at least ``minimum`` (and 64), so that
    the in-place updates compile a few times per run."""
    width = max(64, 1 << (max(n_new - n_old, int(minimum)) - 1).bit_length())
    idx = np.full(width, cap, np.int32)
    idx[:n_new - n_old] = np.arange(n_old, n_new)
    return idx


@partial(jax.jit, static_argnames=("k",))
def top_k(x: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    return jax.lax.top_k(x, k)


@partial(jax.jit, static_argnames=("k", "n"))
def last_row_top_k(x: jax.Array, k: int, n: int) -> tuple[jax.Array, jax.Array]:
    """The top_k of the last row of ``x``, broadcast to ``n`` rows (one program,
    not eager slices and broadcasts)."""
    v, i = jax.lax.top_k(x[-1], k)
    return jnp.broadcast_to(v, (n, k)), jnp.broadcast_to(i, (n, k))


@partial(jax.jit, static_argnames=("k",), donate_argnames=("vals", "idxs"))
def put_top_k(vals, idxs, rows_at, buf, k: int):
    """``(vals, idxs)`` with the rows ``rows_at`` int32[W] replaced by the
    top_k of ``buf``'s rows there (indices past the end are dropped)."""
    v, i = jax.lax.top_k(buf[jnp.minimum(rows_at, buf.shape[0] - 1)], k)
    return vals.at[rows_at].set(v, mode="drop"), idxs.at[rows_at].set(i, mode="drop")


def support_buffer(sup_buf: tuple | None, buf: jax.Array, n_old: int, n_new: int,
                   k: int | None, copies_after: bool = False) -> tuple | None:
    """``jax.lax.top_k(buf, k)`` for the belief buffer, kept from sweep to sweep:
    only the rows ``n_old:n_new`` added since are recomputed (all of them when
    ``k`` or the buffer's size changed; ``copies_after``: the rows from
    ``n_new`` on are copies of the last row, as in :func:`belief_buffer`, and
    its top_k is broadcast to them). ``sup_buf``: the last result, with its
    ``k``, as ``(vals, idxs, k)``; ``None`` when ``k`` is ``None`` (dense)."""
    if k is None:
        return None
    if sup_buf is None or sup_buf[2] != k or sup_buf[0].shape[0] != buf.shape[0]:
        # every row past ``n_new`` is a copy of the last (``b0``): its top_k is
        # broadcast, and only the rows before are computed (the top_k of a whole
        # buffer is costly on long beliefs: 1,600 x 12,800 on RockSample_7_8)
        if not copies_after or n_new == 0 or n_new >= buf.shape[0]:
            return (*top_k(buf, k), k)
        vals, idxs = last_row_top_k(buf, k, buf.shape[0])
        at = new_rows(0, n_new, buf.shape[0])
        at = device_array(at, at.dtype)
        return (*put_top_k(vals, idxs, at, buf, k), k)
    if n_new == n_old:
        return sup_buf
    at = new_rows(n_old, n_new, buf.shape[0])
    return (*put_top_k(sup_buf[0], sup_buf[1], device_array(at, at.dtype), buf, k), k)


@jax.jit
def transpose(x: jax.Array) -> jax.Array:
    """``x.T`` as one program (an eager transpose compiles one per shape too)."""
    return x.T


@jax.jit
def split_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``jax.random.split(key)`` as a pair, in one program (split, then unpacking
    the result eagerly, compiles two on a cold start)."""
    a, b = jax.random.split(key)
    return a, b
