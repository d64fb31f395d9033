"""PBVI on the host: the same algorithm as the XLA driver, in NumPy and SciPy
(float64), with nothing compiled.

On a model of a few hundred states a backup costs microseconds to milliseconds,
while the XLA path waits seconds per program for the compiler; this path runs
the whole solve as NumPy array operations, so a fresh process answers without
waiting for any compilation (``compile_s`` 0, ``programs`` 0).

The algorithm is the XLA driver's (:mod:`pomdpjax.solvers.pbvi.driver`):

- **lower bound**: the set ``Gamma`` starts from the blind-policy vectors; every
  iteration expands the belief set by forward simulation (random, FIB-greedy or
  lower-greedy actions, observations drawn from ``P(o | b, a)``), backs the new
  trajectories up from their last step to their first, and runs Perseus sweeps
  over the whole set (batches of beliefs drawn among those whose value has not
  yet reached its old value, backed up at once). A backup is vectorised over its
  beliefs: the successors ``predict(b, a) * O[a, :, o]`` of a block of beliefs,
  every action and observation (in the sparse form only those of non-zero
  probability, as sparse rows), are scored against every vector in float32
  matrix products (the scores only choose; the vector is built and valued in
  float64).
- **upper bound**: the fast informed bound (:func:`fib_vectors`: iterated down
  from the MDP's values, an upper bound at every iterate), a one-step
  lookahead at ``b0``, and a
  sawtooth bound (:mod:`pomdpjax.solvers.sawtooth`'s definition) tightened by
  upper backups along HSVI-guided trajectories (upper-greedy action, observation
  drawn in proportion to its weighted gap), at ``b0`` and at the point masses.

Random draws come from ``numpy.random.default_rng(seed)``: the same seed gives
the same run, except that the sawtooth rounds are budgeted in seconds
(``upper_share``), as on the XLA path; with ``upper_bound="fib"`` the run
depends on the seed alone.

Guarantees: ``lower`` is the value at ``b0`` of the returned policy's vectors
(float32, each rounded towards ``-inf`` from the float64 vector built, so it
stays a lower bound); with ``policy_vectors="all"`` the policy holds every
distinct vector built, whose value function is uniformly improvable up to that
rounding (as on the XLA path); ``upper`` is an upper bound on ``V*(b0)``.

Limits: tabular models (a dense ``T`` or successor lists) whose ``T`` and
``O`` fit :data:`HOST_MAX_ELEMENTS`, held as :mod:`.hostmodel` describes
(dense, or sparse where ``T`` is); beliefs and vectors are dense float64 rows
of ``S``. In the dense form a backup costs ``O(A O S N)`` per belief (``N``
vectors), in the sparse form ``O(nnz N)`` for its successors' ``nnz``
non-zero entries. During a solve NumPy's OpenBLAS runs on one thread
(:func:`single_threaded_blas`).
"""
from __future__ import annotations

import functools
import time
from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np

from pomdpjax.pytree import device_array
from pomdpjax.solvers.alpha import AlphaVectorPolicy, OfflineResult, linear_model
from pomdpjax.solvers.pbvi.buffers import VectorArchive
from pomdpjax.solvers.pbvi.expansion import (corner_rows, default_max_beliefs,
                                             exploration_settings)
from pomdpjax.solvers.pbvi.hostmodel import (HOST_MAX_ELEMENTS, HostModel, host_fits, host_model,
                                             sparse_form)
from pomdpjax.solvers.pbvi.structure import observations_per_state

__all__ = ["HostModel", "host_model", "host_fits", "sparse_form", "pbvi_host",
           "HOST_MAX_ELEMENTS", "AUTO_MAX_SIZE", "AUTO_MAX_SPARSE_SIZE"]

#: ``backend="auto"`` picks the host path for models of at most this ``S A O``...
AUTO_MAX_SIZE = 1 << 14
#: ... and for models in the sparse form (:mod:`.hostmodel`) of at most this ``S A O``.
AUTO_MAX_SPARSE_SIZE = 1 << 20
#: Entries of the largest temporary array of a block of backups or ratios.
CHUNK = 1 << 21
#: The least time a sawtooth round's passes over its points get (seconds).
MIN_ROUND_S = 0.02
#: Upper backups at every point mass up to this many states.
MAX_CORNER_STATES = 1024


def _openblas_threads() -> tuple[Any, Any] | None:
    """``(get, set)`` of the thread count of the OpenBLAS that NumPy loaded
    (its bundled ``scipy_openblas`` or a system one), through ``ctypes``;
    ``None`` when there is none to find (another BLAS: left as it is)."""
    import ctypes
    import glob
    import os

    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs",
                                  "*openblas*"))
    try:
        with open("/proc/self/maps") as f:
            libs += sorted({ln.split()[-1] for ln in f if "openblas" in ln and ".so" in ln})
    except OSError:
        pass
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                         ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
                         ("openblas_get_num_threads", "openblas_set_num_threads")):
            if hasattr(lib, get) and hasattr(lib, put):
                return getattr(lib, get), getattr(lib, put)
    return None


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Within the block, NumPy's OpenBLAS runs its matrix products on one
    thread (restored after). The host path's products are small (a few
    hundred rows by ``S`` columns): OpenBLAS's threads cost more than they
    give on them, several times more where other work shares the cores."""
    fns = _openblas_threads()
    if fns is None:
        yield
        return
    get, put = fns
    before = int(get())
    put(1)
    try:
        yield
    finally:
        put(before)


def round_down(a: np.ndarray) -> np.ndarray:
    """float32 copy of ``a`` with every entry rounded towards ``-inf`` (so at most ``a``)."""
    f = a.astype(np.float32)
    up = f.astype(np.float64) > a
    f[up] = np.nextafter(f[up], np.float32(-np.inf))
    return f


def blind_vectors(m: HostModel, tol: float = 1e-4, max_iter: int = 10_000) -> np.ndarray:
    """float64[A, S]: "always do ``a``" iterated up from ``min_s R(a, s) / (1 - g)``
    (each iterate at most its policy's value, and at most the next), until an
    iteration moves every vector by at most ``tol``."""
    lo = np.min(m.R, axis=1) / (1.0 - m.gamma)
    al = np.repeat(lo[:, None], m.R.shape[1], axis=1)
    for _ in range(max_iter):
        nxt = np.where(m.term, 0.0, m.R + m.gamma * m.expect_each(al))
        done = np.max(np.abs(nxt - al)) <= tol
        al = nxt
        if done:
            break
    return al


def fib_vectors(m: HostModel, tol: float = 1e-4, max_iter: int = 100_000) -> np.ndarray:
    """float64[A, S]: the fast informed bound's vectors. The MDP's Q-values are
    iterated down from the constant ``max R / (1 - g)`` (``max(R, 0)`` with
    terminal states) until an iteration moves them by at most ``tol``, then
    the FIB's backup from there until one moves them by at most ``tol``.
    Each MDP iterate ``q`` has ``H_mdp q <= q``, and the FIB's backup is at most
    the MDP's (``sum_o max_a' <= max_a'`` inside), so every iterate of either is
    an upper bound; the MDP's iterations cost ``O(A S K)`` against the FIB's
    ``O(A S K O A)``, and the FIB is usually a few of its own iterations from
    the MDP's values (TagAvoid 30 instead of 226, RockSample_7_8 1 of 104)."""
    A, O, S = m.shape
    rmax = float(np.max(m.R))
    if m.term.any():
        rmax = max(rmax, 0.0)
    q = np.full((A, S), rmax / (1.0 - m.gamma))
    for _ in range(max_iter):
        v = np.broadcast_to(q.max(axis=0), q.shape)
        nxt = np.where(m.term, 0.0, m.R + m.gamma * m.expect_each(v))
        done = np.max(np.abs(nxt - q)) <= tol
        q = nxt
        if done:
            break
    K, J = (m.succ[0].shape[2], m.obs[0].shape[2]) if m.succ is not None else (0, 0)
    slots = m.succ is not None and (K * J) ** 2 < K * O
    for _ in range(max_iter):
        qt, nxt = np.ascontiguousarray(q.T), np.empty_like(q)
        for a in range(A):
            nxt[a] = _fib_future(m, qt, a, slots)
        nxt = np.where(m.term, 0.0, m.R + m.gamma * nxt)
        done = np.max(np.abs(nxt - q)) <= tol
        q = nxt
        if done:
            break
    return q


def _fib_future(m: HostModel, qt: np.ndarray, a: int, slots: bool) -> np.ndarray:
    """float64[S]: ``sum_o max_a' sum_s' T[a, s, s'] O[a, s', o] q[a', s']`` for
    ``qt`` float64[S', A'] (``q.T``). With successor and observation lists,
    over the ``M = K J`` (successor, observation) slots of each state: slots
    with the same observation are summed (an ``[S, M, M]`` equality), each
    group's max over ``a'`` counted once (divided among its slots), so the cost
    is ``O(S M^2 A)`` instead of ``O(S K O A)`` (``slots``: the caller's
    choice, where ``M^2 < K O``)."""
    if not slots:
        return m.expect(m.O[a][:, :, None] * qt[:, None, :], a).max(axis=-1).sum(axis=-1)
    ns, ps = m.succ[0][a], m.succ[1][a]                                   # [S, K]
    ob, op = m.obs[0][a][ns], m.obs[1][a][ns]                             # [S, K, J]
    S, K, J = ob.shape
    o = ob.reshape(S, K * J)
    w = (ps[:, :, None] * op).reshape(S, K * J)
    c = w[:, :, None] * np.repeat(qt[ns], J, axis=1)                      # [S, M, A']
    eq = (o[:, :, None] == o[:, None, :]).astype(np.float64)              # [S, M, M]
    g = np.matmul(eq, c).max(axis=-1)                                     # [S, M]
    return np.sum(g / eq.sum(axis=-1), axis=-1)


def lookahead(m: HostModel, q: np.ndarray, b: np.ndarray) -> float:
    """``max_a R(b, a) + g sum_o max_a' q[a'] . (predict(b, a) * O[a, :, o])``: a
    one-step lookahead on the upper vectors ``q`` float64[A, S] at ``b`` float64[S]."""
    bl = m.live(b)
    po = m.successors(bl[None])[0]                                  # [A, O, S']
    return float(np.max(m.R @ bl + m.gamma * np.max(po @ q.T, axis=-1).sum(axis=1)))


class VectorSet:
    """The lower bound's vectors ``alphas`` float64[N, S] with ``actions``
    int32[N], held in buffers whose capacity doubles as vectors join
    (:meth:`add` and :meth:`merge` grow the set in place and return it),
    beside transposed copies (float64 and float32 ``[S, capacity]``, zero past
    ``N``) that products ``B @ alphas.T`` read without copying the set: the
    scores of :func:`best_at_successors` (float32) and :meth:`values`."""

    def __init__(self, m: HostModel, alphas: np.ndarray, actions: np.ndarray) -> None:
        S = m.shape[2]
        self.m = m
        self.n = 0
        self._a = np.zeros((0, S))
        self._u = np.zeros(0, np.int32)
        self._k = np.zeros(0, np.dtype((np.void, 16)))        # row_keys of the rows
        self._t, self._t32 = np.zeros((S, 0)), np.zeros((S, 0), np.float32)
        self._append(np.asarray(alphas, np.float64), np.asarray(actions, np.int32))

    @property
    def alphas(self) -> np.ndarray:
        return self._a[:self.n]

    @property
    def actions(self) -> np.ndarray:
        return self._u[:self.n]

    def __len__(self) -> int:
        return self.n

    def scores(self, B: Any, f32: bool = False) -> np.ndarray:
        """``B @ alphas.T`` float64[M, N] (float32 with ``f32``) for beliefs or
        successors ``B`` [M, S], dense or CSR (a CSR product runs over the
        whole transposed buffer, contiguous, and is then cut to ``N``)."""
        t = self._t32 if f32 else self._t
        if isinstance(B, np.ndarray):
            return B @ t[:, :self.n]
        return (B @ t)[:, :self.n]

    def _append(self, al: np.ndarray, ac: np.ndarray, keys: np.ndarray | None = None) -> None:
        k, n = al.shape[0], self.n
        if n + k > self._a.shape[0]:
            cap = max(64, 1 << (n + k - 1).bit_length())
            for name in ("_a", "_u", "_k"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[:n] = old[:n]
                setattr(self, name, new)
            for name in ("_t", "_t32"):
                old = getattr(self, name)
                new = np.zeros((old.shape[0], cap), old.dtype)
                new[:, :n] = old[:, :n]
                setattr(self, name, new)
        self._a[n:n + k] = al
        self._u[n:n + k] = ac
        self._k[n:n + k] = row_keys(al) if keys is None else keys
        self._t[:, n:n + k] = al.T
        self._t32[:, n:n + k] = al.T
        self.n += k

    def add(self, al: np.ndarray, ac: np.ndarray) -> "VectorSet":
        """Adds the rows of ``al`` float64[k, S] (actions ``ac``) the set lacks."""
        keys = row_keys(al)
        keep = new_rows(self._k[:self.n], keys)
        if keep.size:
            self._append(al[keep], np.asarray(ac)[keep], keys[keep])
        return self

    def merge(self, other: "VectorSet") -> "VectorSet":
        """Adds the rows of ``other`` the set lacks."""
        return self.add(other.alphas, other.actions)

    def values(self, B: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(value float64[M], best row int[M])`` at beliefs ``B`` float64[M, S]
        (or their :meth:`HostModel.rows`)."""
        sc = self.scores(B)
        best = np.argmax(sc, axis=1)
        return sc[np.arange(B.shape[0]), best], best


def row_keys(a: np.ndarray) -> np.ndarray:
    """A hashable, sortable 16-byte key per row of ``a`` float[n, S] (a void
    array [n]): two 64-bit hashes of the row's float64 bits (``-0.0`` folded
    into ``0.0``), each entry's bits mixed (SplitMix64's finaliser) and summed
    with random odd weights modulo 2^64. Equal rows, equal keys; two distinct
    rows share a key with probability about 2^-64 (the repeat then dropped, a
    vector or a belief, which only costs that row). Hashing costs ``O(n S)``;
    keying a row by all its bytes made ``np.unique`` and ``np.isin`` sort keys
    of ``8 S`` bytes (RockSample_7_8: 100 kB a row)."""
    bits = np.ascontiguousarray(np.asarray(a, np.float64) + 0.0).view(np.uint64)
    n, S = bits.shape
    w = _hash_weights(S)
    out = np.empty((n, 2), np.uint64)
    step = max(1, CHUNK // max(S, 1))
    for lo in range(0, n, step):
        z = bits[lo:lo + step].copy()
        z ^= z >> np.uint64(30)
        z *= np.uint64(0xBF58476D1CE4E5B9)
        z ^= z >> np.uint64(27)
        z *= np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
        out[lo:lo + step, 0] = (z * w[:, 0]).sum(axis=1)
        out[lo:lo + step, 1] = (z * w[:, 1]).sum(axis=1)
    return out.view(np.dtype((np.void, 16))).reshape(n)


@functools.lru_cache(maxsize=8)
def _hash_weights(S: int) -> np.ndarray:
    """uint64[S, 2]: :func:`row_keys`' fixed random odd weights for rows of ``S``."""
    return np.random.default_rng(0x5EED).integers(0, 2**63, (S, 2), np.uint64) * 2 + 1


def new_rows(held: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Indices of the rows whose keys ``rows`` (:func:`row_keys`) are neither
    in ``held`` (keys) nor repeat an earlier row's (ascending)."""
    _, first = np.unique(rows, return_index=True)
    first = np.sort(first)
    if held.shape[0] == 0 or first.size == 0:
        return first
    return first[~np.isin(rows[first], held)]


def best_at_successors(vs: VectorSet, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(index int[M, A, O], score float32[M, A, O])``: the vector of ``vs``
    best at each unnormalised successor of beliefs ``B`` float64[M, S] (live
    mass only) and its score ``alpha . P(o | b, a) b^{a,o}`` (float32). Dense
    form: every successor of a block of beliefs against every vector, one
    matrix product per block. Sparse form: only the successors of non-zero
    probability, as sparse rows (:meth:`HostModel.sparse_successors`). A
    successor of probability 0 scores 0 and takes vector 0 in both."""
    m = vs.m
    A, O, S = m.shape
    M, N = B.shape[0], len(vs)
    if not m.sparse:
        idx, best = [], []
        step = max(1, CHUNK // (A * O * max(N, S)))
        for lo in range(0, M, step):
            succ = m.successors(B[lo:lo + step]).astype(np.float32).reshape(-1, S)
            sc = vs.scores(succ, f32=True).reshape(-1, A, O, N)
            k = np.argmax(sc, axis=-1)
            idx.append(k)
            best.append(np.take_along_axis(sc, k[..., None], axis=-1)[..., 0])
        return np.concatenate(idx), np.concatenate(best)
    succ = m.sparse_successors(B)
    rows = np.flatnonzero(np.diff(succ.indptr))                     # non-zero probability
    idx, best = np.zeros(M * A * O, np.int64), np.zeros(M * A * O, np.float32)
    step = max(1, CHUNK // max(N, 1))
    for lo in range(0, rows.size, step):
        r = rows[lo:lo + step]
        sc = vs.scores(succ[r].astype(np.float32), f32=True)            # [r, N]
        k = np.argmax(sc, axis=1)
        idx[r], best[r] = k, sc[np.arange(r.size), k]
    return idx.reshape(M, A, O), best.reshape(M, A, O)


def backup(vs: VectorSet, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point-based backups at beliefs ``B`` float64[M, S] against ``vs``:
    ``(vectors float64[M, S], actions int32[M], values float64[M])``, each the
    best action's ``R_a + g T_a sum_o O[a, :, o] alpha_{i*(b, a, o)}`` (0 at
    terminal states, ``i*`` the vector best at the successor ``b^{a,o}``) and
    its value at ``b``. Vectorised over the beliefs: the successors are scored
    against every vector in float32 matrix products
    (:func:`best_at_successors`). The scores only choose ``a`` and ``i*``; the
    vector is then built (in blocks of at most :data:`CHUNK` entries), and its
    value taken, in float64, so it is exactly the value of the conditional
    plan it stands for (up to float64 rounding), whatever a float32 near-tie
    chose."""
    m = vs.m
    A, O, S = m.shape
    M = B.shape[0]
    bl = m.live(B)
    idx, best = best_at_successors(vs, bl)
    q = bl @ m.R.T + m.gamma * best.sum(axis=-1, dtype=np.float64)      # [M, A]
    a = np.argmax(q, axis=1)
    ii = idx[np.arange(M), a]                                           # [M, O]
    vec = np.empty((M, S))
    step = max(1, CHUNK // (O * S))
    for lo in range(0, M, step):
        al, il = a[lo:lo + step], ii[lo:lo + step]
        w = np.einsum("nos,nos->ns", m.O_t[al], vs.alphas[il])          # [n, S']
        fut = np.zeros_like(w)
        for act in np.unique(al):         # T[a] w, action by action (no [n, S, S] gather)
            rows = al == act
            fut[rows] = m.expect_rows(w[rows], act)
        vec[lo:lo + step] = np.where(m.term, 0.0, m.R[al] + m.gamma * fut)
    return vec, a.astype(np.int32), np.einsum("ns,ns->n", B, vec)


def perseus_sweep(vs: VectorSet, B: np.ndarray, rng: np.random.Generator, batch: int,
                  always: np.ndarray) -> VectorSet:
    """One Perseus sweep over beliefs ``B`` float64[M, S]: batches of ``batch``
    beliefs drawn among those whose value under the new set is still below their
    value under ``vs`` (the rows ``always`` int[k] in the first batch), backed up
    at once against ``vs``; a backup's vector is kept where it is at least as
    good at its belief, the belief's old best vector otherwise. Returns the new
    set (every belief's value at least its old one)."""
    M = B.shape[0]
    Bq = vs.m.rows(B)                     # a CSR copy in the sparse form
    v_old, best_old = vs.values(Bq)
    new_v = np.full(M, -np.inf)
    pending = np.ones(M, bool)
    parts_a, parts_u, old_rows = [], [], []
    first = np.unique(np.asarray(always, np.int64))
    while pending.any():
        cand = np.flatnonzero(pending)
        if first.size:
            cand = np.setdiff1d(cand, first)
            pick = np.concatenate([first, rng.permutation(cand)[:max(0, batch - first.size)]])
            first = first[:0]
        else:
            pick = rng.permutation(cand)[:batch]
        vec, act, val = backup(vs, B[pick])
        good = val >= v_old[pick]
        old_rows.append(best_old[pick[~good]])
        parts_a.append(vec[good])
        parts_u.append(act[good])
        got = np.concatenate([vec[good], vs.alphas[best_old[pick[~good]]]])
        new_v = np.maximum(new_v, np.max(Bq @ got.T, axis=1))
        pending = new_v < v_old
        pending[pick] = False
    keep = np.unique(np.concatenate(old_rows))
    new = VectorSet(vs.m, vs.alphas[:0], vs.actions[:0])
    return new.add(np.concatenate(parts_a + [vs.alphas[keep]]),
                   np.concatenate(parts_u + [vs.actions[keep]]))


class HostSawtooth:
    """The sawtooth upper bound (:mod:`pomdpjax.solvers.sawtooth`'s definition)
    in float64: FIB vectors ``q`` float64[A, S], corner values ``corner``
    float64[S] (at most ``max_a q[a]``) and points ``pts`` float64[U, S] with
    upper values ``vals`` float64[U]."""

    def __init__(self, m: HostModel, q: np.ndarray) -> None:
        self.m = m
        self.q = q
        self.corner = np.max(q, axis=0)
        S = q.shape[1]
        self.pts = np.zeros((0, S))
        self.vals = np.zeros(0)
        self.inv = np.zeros((0, S))       # 1 / pts on their supports, inf elsewhere
        self.supp = np.zeros((0, S), np.float32)
        self.index: dict[bytes, int] = {}     # point keys (:func:`belief_keys`)

    def __len__(self) -> int:
        return self.pts.shape[0]

    def values(self, p: np.ndarray) -> np.ndarray:
        """float64[n]: the bound at non-negative vectors ``p`` float64[n, S] (it is
        positively homogeneous: unnormalised successors give ``P(o) V(b^{a,o})``).
        A point counts only where ``p`` covers its support (a matrix product of
        the zero patterns finds those pairs); its ratio ``min_s p(s) / b_i(s)``
        is computed for those pairs alone, in blocks of :data:`CHUNK` entries."""
        fib = np.max(p @ self.q.T, axis=1)
        lin = p @ self.corner
        if not len(self):
            return np.minimum(fib, lin)
        delta = np.minimum(self.vals - self.pts @ self.corner, 0.0)          # [U]
        miss = (p <= 0).astype(np.float32) @ self.supp.T                      # [n, U]
        ni, ui = np.nonzero((miss < 0.5) & (delta < 0)[None])
        term = np.zeros(p.shape[0])
        step = max(1, CHUNK // p.shape[1])
        with np.errstate(invalid="ignore"):
            for lo in range(0, ni.size, step):
                n_, u_ = ni[lo:lo + step], ui[lo:lo + step]
                r = np.fmin.reduce(p[n_] * self.inv[u_], axis=1)               # nan ignored
                np.minimum.at(term, n_, r * delta[u_])
        return np.minimum(fib, lin + term)

    def q_values(self, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Q float64[n, A], V float64[n, A, O])``: upper Q-values
        ``R(b, a) + g sum_o V(p_{a,o})`` at beliefs ``B`` float64[n, S], and the
        bound at each unnormalised successor ``p_{a,o} = predict(b_live, a) *
        O[a, :, o]``."""
        m = self.m
        A, O, S = m.shape
        bl = m.live(B)
        po = m.successors(bl)                                                   # [n, A, O, S']
        v = self.values(po.reshape(-1, S)).reshape(-1, A, O)
        return bl @ m.R.T + m.gamma * v.sum(axis=-1), v

    def add(self, B: np.ndarray, v: np.ndarray) -> None:
        """Adds the points ``(B[i], v[i])`` (beliefs float64[n, S], upper values)
        that lower the bound at their own belief; a belief held already (same
        entries to 6 decimals) keeps the smaller value."""
        keep = v < self.values(B) - 1e-12
        B, v = B[keep], v[keep]
        fresh: dict[bytes, int] = {}
        for i, k in enumerate(belief_keys(B)):
            j = self.index.get(k)
            if j is not None:
                self.vals[j] = min(self.vals[j], v[i])
            elif k not in fresh or v[i] < v[fresh[k]]:
                fresh[k] = i
        if not fresh:
            return
        for n, k in enumerate(fresh):
            self.index[k] = len(self) + n
        B, v = B[list(fresh.values())], v[list(fresh.values())]
        inv = np.full(B.shape, np.inf)
        pos = B > 0
        inv[pos] = 1.0 / B[pos]
        self.pts = np.concatenate([self.pts, B])
        self.vals = np.concatenate([self.vals, v])
        self.inv = np.concatenate([self.inv, inv])
        self.supp = np.concatenate([self.supp, pos.astype(np.float32)])

    def backup_points(self, deadline: float) -> float:
        """Upper backups at every live point mass, then every point, in blocks
        (each block against the bound as it stands), each value lowered where
        its backup is smaller, until done or ``time.perf_counter()`` passes
        ``deadline`` (a partial pass leaves valid bounds); returns the largest
        change (``inf`` when stopped short)."""
        S = self.q.shape[1]
        rows = np.concatenate([np.flatnonzero(~self.m.term), S + np.arange(len(self))])
        A, O, _ = self.m.shape
        step = max(1, CHUNK // (A * O * max(1, len(self)) * 4))
        change = 0.0
        for lo in range(0, rows.size, step):
            if time.perf_counter() > deadline:
                return np.inf
            r = rows[lo:lo + step]
            corner, point = r[r < S], r[r >= S] - S
            E = np.zeros((corner.size, S))
            E[np.arange(corner.size), corner] = 1.0
            v = np.max(self.q_values(np.concatenate([E, self.pts[point]]))[0], axis=1)
            vc, vp = v[:corner.size], v[corner.size:]
            change = max(change, float(np.max(self.corner[corner] - vc, initial=0.0)),
                         float(np.max(self.vals[point] - vp, initial=0.0)))
            self.corner[corner] = np.minimum(self.corner[corner], vc)
            self.vals[point] = np.minimum(self.vals[point], vp)
        return change

def simulate(m: HostModel, rng: np.random.Generator, vs: VectorSet, q_up: np.ndarray,
             num_traj: int, depth: int, eps_random: float, p_upper: float,
             saw: HostSawtooth | None = None, guided: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(beliefs float64[depth, K, S], live bool[depth, K])`` along ``K =
    num_traj`` trajectories from ``b0`` simulated together (a loop over the
    steps): each step takes a random action (``eps_random``), the FIB's greedy
    action (``p_upper``) or the lower bound's, and draws the observation from
    ``P(o | b, a)``. With ``saw``, the first ``guided`` trajectories follow
    HSVI's rule instead (the largest upper Q-value's action, except for the
    random ones; the observation drawn in proportion to ``V_up(p_{a,o}) -
    V_lo(p_{a,o})``). A trajectory ends at a belief without live mass."""
    A, O, S = m.shape
    K = num_traj
    G = min(guided, K) if saw is not None else 0
    u = rng.random((depth, K, 3))
    b = np.broadcast_to(m.b0, (K, S)).copy()
    alive = np.ones(K, bool)
    out_b, out_ok = np.zeros((depth, K, S)), np.zeros((depth, K), bool)
    for t in range(depth):
        a_low = vs.actions[vs.values(b)[1]]
        a_up = np.argmax(b @ q_up.T, axis=1)
        up_v = None
        if G:
            qg, up_v = saw.q_values(b[:G])
            a_low[:G] = a_up[:G] = np.argmax(qg, axis=1)
        a_rand = np.minimum((u[t, :, 1] * A).astype(np.int64), A - 1)
        a = np.where(u[t, :, 0] < eps_random, a_rand,
                     np.where(u[t, :, 0] < eps_random + p_upper, a_up, a_low))
        pred = np.zeros((K, S))
        for act in np.unique(a):
            pred[a == act] = m.predict(b[a == act], act)
        po = pred[:, :, None] * m.O[a]                                           # [K, S', O]
        p_obs = np.maximum(po.sum(axis=1), 0.0)                                  # [K, O]
        w = p_obs.copy()
        if G:
            pg = np.swapaxes(po[:G], 1, 2)                                       # [G, O, S']
            lo = np.max(pg @ vs.alphas.T, axis=-1)                               # [G, O]
            gap = np.where(p_obs[:G] > 0,
                           np.maximum(up_v[np.arange(G), a[:G]] - lo, 0.0), 0.0)
            w[:G] = np.where(gap.sum(axis=1, keepdims=True) > 0, gap, p_obs[:G])
        cdf = np.cumsum(w, axis=1)
        o = np.minimum(np.sum(cdf < u[t, :, 2:3] * cdf[:, -1:], axis=1), O - 1)
        p_o = p_obs[np.arange(K), o]
        nb = po[np.arange(K), :, o] / np.maximum(p_o, 1e-300)[:, None]
        alive = alive & (m.live(nb).sum(axis=1) > 1e-6) & (p_o > 0)
        b = np.where(alive[:, None], nb, b)
        out_b[t], out_ok[t] = b, alive
    return out_b, out_ok


def initial_beliefs(m: HostModel, max_beliefs: int, root_children: bool,
                    corner_beliefs: bool | None) -> np.ndarray:
    """float64[k, S]: ``b0``'s children (every action and observation of
    non-zero probability, a live belief, where they fill at most a quarter of
    ``max_beliefs``) and the point mass of every live state (``None``: where
    they fill at most half of it), as the XLA path's
    :func:`~pomdpjax.solvers.pbvi.expansion.initial_beliefs`."""
    A, O, S = m.shape
    live = np.flatnonzero(~m.term)
    rows = []
    if root_children and 4 * A * O <= max_beliefs:
        po = m.successors(m.b0[None])[0]                                        # [A, O, S']
        p_o = po.sum(axis=-1)
        kids = po / np.maximum(p_o, 1e-300)[..., None]
        keep = (p_o > 0) & (m.live(kids).sum(axis=-1) > 1e-6)
        rows.append(kids[keep])
    rows += corner_rows(live, S, max_beliefs, corner_beliefs)
    return np.concatenate(rows) if rows else np.zeros((0, S))


def belief_keys(B: np.ndarray) -> list[bytes]:
    """A key per belief row: :func:`row_keys` of its entries rounded to 6 decimals."""
    return [k.tobytes() for k in row_keys(np.round(B, 6))]


class HostRun:
    """One host PBVI run: its state and the steps of :func:`pbvi_host`'s loop
    (:meth:`expand`, :meth:`sweep`, :meth:`stalled`), as the XLA driver's ``Run``."""

    def __init__(self, model: Any, time_limit: float, *, seed: int, max_beliefs: int | None,
                 num_trajectories: int | None, depth: int | None,
                 sweeps_per_expansion: int | str | None, batch: int, trajectory_backups: bool,
                 keep_all_vectors: bool, eps_random: float, p_upper: float | None,
                 root_children: bool, corner_beliefs: bool | None, upper_bound: str,
                 upper_share: float, upper_trajectories: int, target_lower: float | None,
                 tol: float, max_sweeps: int, verbose: bool) -> None:
        self.t0 = time.perf_counter()
        self.m = m = host_model(model)
        A, O, S = m.shape
        obs_k = observations_per_state(linear_model(model))
        self.depth, self.num_trajectories, self.p_upper, spe_default = exploration_settings(
            obs_k, m.gamma, depth, num_trajectories, p_upper, eps_random)
        self.eps_random, self.tl, self.batch = eps_random, time_limit, int(batch)
        self.trajectory_backups, self.keep_all = trajectory_backups, keep_all_vectors
        self.upper_share, self.n_up = upper_share, int(upper_trajectories)
        self.target_lower, self.tol, self.max_sweeps = target_lower, tol, max_sweeps
        self.verbose = verbose
        self.max_b = (int(max_beliefs) if max_beliefs is not None
                      else default_max_beliefs(linear_model(model)))
        self.rng = np.random.default_rng(seed)
        # upper: FIB, its lookahead at b0, and the sawtooth where on
        self.q_up = fib_vectors(m)
        self.upper = min(float(np.max(self.q_up @ m.b0)), lookahead(m, self.q_up, m.b0))
        self.saw = HostSawtooth(m, self.q_up) if upper_bound in ("auto", "sawtooth") else None
        self.upper_s = 0.0
        # lower: the blind vectors, the archive, the belief set
        blind = blind_vectors(m)
        self.vs = VectorSet(m, blind, np.arange(A, dtype=np.int32))
        self.archive = VectorArchive()
        self.lower = -np.inf
        self.archive_add(self.vs.alphas, self.vs.actions)
        self.B = m.b0[None].copy()
        self.seen = set(belief_keys(self.B))
        self.full = self.saturated = False
        self.add_beliefs(initial_beliefs(m, self.max_b, root_children, corner_beliefs))
        if sweeps_per_expansion is None:
            sweeps_per_expansion = spe_default
        self.spe_auto = sweeps_per_expansion == "auto"
        self.spe = 2 if self.spe_auto else int(sweeps_per_expansion)
        self.since_expansion = self.spe
        self.sweeps = self.stalls = self.upper_stalls = 0
        self.improved = 0.0
        self.hist = [(self.wall(), self.lower, self.upper)]
        self.time_to_target = (0.0 if target_lower is not None and self.lower >= target_lower
                               else None)

    def wall(self) -> float:
        return time.perf_counter() - self.t0

    def archive_add(self, al: np.ndarray, ac: np.ndarray) -> None:
        """Adds vectors (float64[k, S]) to the archive, as float32 rounded down,
        and raises ``lower`` to their best value at ``b0``."""
        if al.shape[0]:
            f = round_down(al)
            self.archive.add(f, ac)
            self.lower = max(self.lower, float(np.max(f.astype(np.float64) @ self.m.b0)))

    def add_beliefs(self, rows: np.ndarray) -> int:
        """Adds the new rows (beliefs float64[k, S]) until the set holds ``max_b``;
        returns how many were added (``full`` set when the cap stopped it)."""
        take = []
        for i, k in enumerate(belief_keys(rows)):
            if self.B.shape[0] + len(take) >= self.max_b:
                self.full = True
                break
            if k not in self.seen:
                self.seen.add(k)
                take.append(i)
        if take:
            new = rows[take]
            self.B = np.concatenate([self.B, new / new.sum(axis=1, keepdims=True)])
        return len(take)

    def record(self, what: str) -> bool:
        """Appends ``(seconds, lower, upper)`` to the history; True when the
        lower bound meets ``target_lower`` for the first time."""
        now = self.wall()
        self.hist.append((now, self.lower, self.upper))
        if self.verbose:
            print(f"[pbvi numpy] t={now:.2f}s {what} lower={self.lower:.4f} "
                  f"upper={self.upper:.4f}")
        if (self.target_lower is not None and self.lower >= self.target_lower
                and self.time_to_target is None):
            self.time_to_target = now
            return True
        return False

    def out_of_time(self) -> bool:
        return self.sweeps > 0 and self.wall() >= self.tl

    def finished(self) -> bool:
        if self.out_of_time() or self.sweeps >= self.max_sweeps:
            return True
        if self.time_to_target is not None:
            return True
        return self.upper - self.lower <= self.tol

    def expand(self) -> bool:
        """One expansion: trajectories (the first ``upper_trajectories`` guided
        by the sawtooth when its round is due: at most ``upper_share`` of the
        time so far, or always once the lower bound stalls), their lower backup
        last step first, the sawtooth round, and their beliefs joining the set.
        True when the run stops here (target met, or out of time)."""
        self.since_expansion = 0
        tighten = self.saw is not None and (self.stalls > 0 or self.upper_s
                                            <= self.upper_share * self.wall())
        tu = self.wall()
        traj, ok = simulate(self.m, self.rng, self.vs, self.q_up, self.num_trajectories,
                            self.depth, self.eps_random, self.p_upper,
                            self.saw if tighten else None, self.n_up)
        if tighten:
            self.upper_s += self.wall() - tu
        if self.out_of_time():
            return True
        if self.trajectory_backups and self.backup_trajectories(traj, ok):
            return True
        if tighten:
            if self.out_of_time():
                return True
            tu = self.wall()
            # the share's balance, at least MIN_ROUND_S; the time left once the
            # lower bound has stalled (the sweeps then change nothing)
            budget = (self.tl - self.wall() if self.stalls > 0 else
                      max(MIN_ROUND_S, self.upper_share * self.wall() - self.upper_s))
            self.tighten_upper(traj[:, :self.n_up], ok[:, :self.n_up], budget)
            self.upper_s += self.wall() - tu
        rows = np.swapaxes(traj, 0, 1)[np.swapaxes(ok, 0, 1)]     # trajectory by trajectory
        self.saturated = self.add_beliefs(rows) == 0
        return False

    def backup_trajectories(self, traj: np.ndarray, ok: np.ndarray) -> bool:
        """Backs up the trajectories' beliefs (float64[H, K, S], live where
        ``ok``) step by step from the last, then ``b0``, each step's vectors
        joining the set where they raise their belief's value; True when the
        lower bound meets ``target_lower``."""
        before = self.lower
        got_a, got_u = [], []
        for rows in [traj[t][ok[t]] for t in range(traj.shape[0] - 1, -1, -1)] + [self.m.b0[None]]:
            if rows.shape[0] == 0:
                continue
            vec, act, val = backup(self.vs, rows)
            up = val > self.vs.values(rows)[0] + 1e-12
            if up.any():
                self.vs = self.vs.add(vec[up], act[up])
                got_a.append(vec[up])
                got_u.append(act[up])
        if got_a:
            self.archive_add(np.concatenate(got_a), np.concatenate(got_u))
        if self.lower > before:
            return self.record(f"trajectory backup |Gamma|={len(self.vs)}")
        return False

    def tighten_upper(self, traj: np.ndarray, ok: np.ndarray, budget: float) -> None:
        """Upper backups along guided trajectories (float64[H, G, S], live where
        ``ok``) from the last step, their beliefs joining the sawtooth's
        points, then at ``b0``, then passes of backups at every point mass (up
        to :data:`MAX_CORNER_STATES` states) and point until a pass changes no
        value by more than ``tol (1 - g)``; all within ``budget`` seconds
        (checked between steps and blocks; ``b0``'s backup always runs), and
        ``upper`` follows."""
        saw, t_end = self.saw, time.perf_counter() + budget
        for t in range(traj.shape[0] - 1, -1, -1):
            rows = traj[t][ok[t]]
            if time.perf_counter() > t_end:
                break
            if rows.shape[0]:
                saw.add(rows, np.max(saw.q_values(rows)[0], axis=1))
        b0 = self.m.b0[None]
        saw.add(b0, np.max(saw.q_values(b0)[0], axis=1))
        if self.m.b0.shape[0] <= MAX_CORNER_STATES:
            thr = self.tol * (1.0 - self.m.gamma)
            while time.perf_counter() < t_end and saw.backup_points(t_end) > thr:
                pass
        self.upper = min(self.upper, float(saw.values(b0)[0]))

    def sweep(self) -> None:
        """One Perseus sweep over the belief set (``b0`` always backed up); the
        new set replaces the old (joins it with ``keep_all_vectors``)."""
        new = perseus_sweep(self.vs, self.B, self.rng, self.batch, np.zeros(1, np.int64))
        self.vs = self.vs.merge(new) if self.keep_all else new      # (merge: in place)
        if not np.all(np.isfinite(self.vs.alphas)):
            raise FloatingPointError("pbvi produced non-finite alpha vectors (check the model)")
        start = self.lower
        self.archive_add(self.vs.alphas, self.vs.actions)
        self.sweeps += 1
        self.improved = self.lower - start
        self.record(f"sweep={self.sweeps} |B|={self.B.shape[0]} |Gamma|={len(self.vs)}")
        self.since_expansion += 1

    def stalled(self, lower_start: float, upper_before: float, expanded: bool) -> bool:
        """Whether the run has stalled (set full or adding nothing, the lower
        bound not moving for three sweeps, and the sawtooth's last two rounds
        not moving the upper bound); drops ``"auto"`` sweeps per expansion to 1
        after a sweep alone that left the lower bound unchanged."""
        thr = self.tol * (1.0 - self.m.gamma)
        moved = self.lower - lower_start
        if self.spe_auto and not expanded and moved < thr:
            self.spe = 1
        self.stalls = self.stalls + 1 if (self.full or self.saturated) and moved < thr else 0
        if self.saw is not None:
            self.upper_stalls = self.upper_stalls + 1 if upper_before - self.upper < thr else 0
        return self.stalls >= 3 and (self.saw is None or self.full or self.upper_stalls >= 2)

    def result(self, policy_vectors: str) -> OfflineResult:
        """The run's :class:`OfflineResult` (see :func:`pbvi_host`)."""
        if policy_vectors == "all":
            pol_a, pol_u = self.archive.arrays()
        else:
            pol_a, pol_u = round_down(self.vs.alphas), self.vs.actions
        value = float(np.max(pol_a.astype(np.float64) @ self.m.b0))
        # uploaded with device_put: jnp.asarray would compile a small program
        policy = AlphaVectorPolicy(device_array(pol_a, np.float32),
                                   device_array(pol_u, np.int32))
        return OfflineResult(
            policy=policy, lower=value, upper=self.upper, value=value, wall_s=self.wall(),
            iterations=self.sweeps, history=tuple(self.hist),
            info={"solver": "pbvi", "backend": "numpy", "beliefs": int(self.B.shape[0]),
                  "vectors": len(self.vs), "policy_vectors": int(pol_a.shape[0]),
                  "time_to_target": self.time_to_target, "sweeps_per_expansion": self.spe,
                  "trajectories": self.num_trajectories, "depth": self.depth,
                  "p_upper": float(self.p_upper), "support": None, "obs_support": None,
                  "upper_points": 0 if self.saw is None else len(self.saw),
                  "upper_s": self.upper_s, "compile_s": 0.0, "optimized": False,
                  "programs": 0, "programs_cached": 0, "programs_by_function": {},
                  "upper_kind": "fib+lookahead" if self.saw is None else "sawtooth"})


def pbvi_host(model: Any, time_limit: float, *, policy_vectors: str = "all",
              **settings: Any) -> OfflineResult:
    """:func:`~pomdpjax.solvers.pbvi.pbvi` with ``backend="numpy"`` (its
    settings, checked there, less the XLA-only ones): the loop of expansions and
    sweeps on a :class:`HostRun`. ``time_limit`` counts wall seconds (nothing
    compiles); the clock is read after each phase, as on the XLA path.

    Returns an :class:`OfflineResult` as the XLA path's (``info["backend"]``
    ``"numpy"``, ``compile_s`` 0.0, ``programs`` 0), ``lower`` equal to the
    returned policy's value at ``b0`` (see the module doc)."""
    with single_threaded_blas():
        return _solve(HostRun(model, time_limit, **settings), policy_vectors)


def _solve(run: HostRun, policy_vectors: str) -> OfflineResult:
    """:func:`pbvi_host`'s loop on ``run``."""
    while not run.finished():
        lower_start, upper_before = run.lower, run.upper
        expanded = not run.full and run.since_expansion >= run.spe
        if expanded and run.expand():
            break
        if run.out_of_time():
            break
        run.sweep()
        if run.stalled(lower_start, upper_before, expanded):
            break
    return run.result(policy_vectors)
