"""A tabular model's arrays on the host for PBVI's NumPy backend, dense or sparse.

:class:`HostModel` holds ``T`` two ways, chosen once per model:

- **dense** (``T`` float64[A, S, S']): small models, or models whose transitions
  are dense; every product is a BLAS matrix product;
- **sparse** (``Ts``, one ``scipy.sparse`` CSR matrix ``[S, S']`` per action):
  models of more than :data:`SPARSE_MIN_STATES` states whose ``T`` has at most
  :data:`SPARSE_MAX_DENSITY` of its entries non-zero (TagAvoid's 870 states, 5
  successors per row; RockSample's one or two). Successor beliefs are then
  built as sparse rows (:meth:`HostModel.sparse_successors`), holding only the
  action-observation pairs of non-zero probability and their supports, so a
  backup's scoring costs ``O(nnz N)`` rather than ``O(A O S N)``.

Both forms give the same numbers up to float64 rounding (the order of the sums
differs); which one a model takes is ``HostModel.sparse``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from pomdpjax.solvers.alpha import check_discount, linear_model

__all__ = ["HostModel", "host_model", "host_fits", "sparse_form", "HOST_MAX_ELEMENTS",
           "SPARSE_MIN_STATES", "SPARSE_MAX_DENSITY", "MAX_LIST_SUCCESSORS"]

#: The most entries of ``O`` (``A S O``), of a dense ``T`` (``A S^2``) or of a
#: sparse one (``A S K``) the host path takes.
HOST_MAX_ELEMENTS = 1 << 24
#: Models of more states than this whose ``T`` is sparse take the sparse form.
SPARSE_MIN_STATES = 128
#: ... where at most this share of ``T``'s ``A S^2`` entries is non-zero.
SPARSE_MAX_DENSITY = 0.05
#: The sparse form also keeps ``T`` as padded successor lists where no row has
#: more successors than this: ``T[a] @ X`` is then ``K`` row gathers, several
#: times faster than SciPy's CSR product with a few columns.
MAX_LIST_SUCCESSORS = 16


@dataclasses.dataclass(frozen=True)
class HostModel:
    """A tabular model's arrays on the host, in float64.

    Attributes:
      T: float64[A, S, S'] transitions (dense form), or ``None`` (sparse form).
      Ts: the sparse form's ``T[a]`` as CSR matrices float64[S, S'] (a tuple of
        ``A``), or ``None``; Tt: their transposes (CSR float64[S', S]); Tcat:
        ``[T[0] | ... | T[A-1]]`` (CSR float64[S, A S']).
      succ: the sparse form's successor lists ``(states int64[A, S, K], probs
        float64[A, S, K])`` (padding: state ``s``, probability 0) where ``K`` is
        at most :data:`MAX_LIST_SUCCESSORS`, else ``None``.
      obs: with ``succ``, the observations of non-zero probability per ``(a,
        s')`` as lists ``(obs int64[A, S', J], probs float64[A, S', J])``
        (padding: observation 0, probability 0); else ``None``.
      O: float64[A, S', O] observations; O_t: float64[A, O, S'] (axes swapped).
      R: float64[A, S] expected rewards, 0 at terminal states.
      b0: float64[S]; term: bool[S] terminal states; gamma: the discount.
    """

    T: np.ndarray | None
    Ts: tuple | None
    Tt: tuple | None
    Tcat: Any
    succ: tuple | None
    obs: tuple | None
    O: np.ndarray
    O_t: np.ndarray
    R: np.ndarray
    b0: np.ndarray
    term: np.ndarray
    gamma: float

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(A, O, S)``."""
        return self.O.shape[0], self.O.shape[2], self.O.shape[1]

    @property
    def sparse(self) -> bool:
        """Whether ``T`` is held as sparse matrices."""
        return self.T is None

    def live(self, b: np.ndarray) -> np.ndarray:
        """``b`` float64[..., S] without its terminal-state mass (worth 0)."""
        return np.where(self.term, 0.0, b)

    def rows(self, B: np.ndarray) -> Any:
        """``B`` float64[n, S] as the operand of products ``B @ X``: a CSR copy in
        the sparse form (beliefs there have small supports), ``B`` itself otherwise."""
        if self.T is not None:
            return B
        import scipy.sparse as sp

        return sp.csr_matrix(B)

    def predict(self, B: np.ndarray, a: int) -> np.ndarray:
        """float64[n, S']: ``B @ T[a]`` for ``B`` float64[n, S]."""
        if self.T is not None:
            return B @ self.T[a]
        return np.ascontiguousarray((self.Tt[a] @ B.T).T)

    def predict_all(self, B: np.ndarray) -> np.ndarray:
        """float64[n, A, S']: ``B @ T[a]`` for every action."""
        A, _, S = self.shape
        if self.T is not None:
            return (B @ self.T.transpose(1, 0, 2).reshape(S, A * S)).reshape(-1, A, S)
        return np.stack([self.predict(B, a) for a in range(A)], axis=1)

    def expect(self, X: np.ndarray, a: int) -> np.ndarray:
        """float64[S, ...]: ``T[a] @ X`` for ``X`` float64[S', ...]."""
        if self.succ is not None:
            ns, ps = self.succ[0][a], self.succ[1][a]                  # [S, K]
            tail = (slice(None),) + (None,) * (X.ndim - 1)
            out = X[ns[:, 0]] * ps[:, 0][tail]
            for k in range(1, ns.shape[1]):
                out += X[ns[:, k]] * ps[:, k][tail]
            return out
        T = self.T[a] if self.T is not None else self.Ts[a]
        return (T @ X.reshape(X.shape[0], -1)).reshape((-1,) + X.shape[1:])

    def expect_each(self, X: np.ndarray) -> np.ndarray:
        """float64[A, S]: ``T[a] @ X[a]`` for every action, ``X`` float64[A, S']."""
        out = np.empty((X.shape[0], self.shape[2]))
        for a in range(X.shape[0]):          # into one buffer (np.stack copies it again)
            out[a] = self.expect(X[a], a)
        return out

    def expect_rows(self, W: np.ndarray, a: int) -> np.ndarray:
        """float64[n, S]: ``W @ T[a].T`` for ``W`` float64[n, S'] (each row's
        expectation under ``a``)."""
        if self.succ is not None:
            ns, ps = self.succ[0][a], self.succ[1][a]
            out = W[:, ns[:, 0]] * ps[:, 0]
            for k in range(1, ns.shape[1]):
                out += W[:, ns[:, k]] * ps[:, k]
            return out
        if self.T is not None:
            return W @ self.T[a].T
        return np.ascontiguousarray((self.Ts[a] @ W.T).T)

    def successors(self, B: np.ndarray) -> np.ndarray:
        """float64[n, A, O, S']: the unnormalised successors ``predict(b, a) *
        O[a, :, o]`` of beliefs ``B`` float64[n, S] (``P(o | b, a) b^{a,o}``)."""
        return self.predict_all(B)[:, :, None, :] * self.O_t[None]

    def sparse_successors(self, B: np.ndarray) -> Any:
        """The successors of :meth:`successors` as one CSR matrix float64[n A O, S']
        (row ``(i A + a) O + o``), holding only their non-zero entries: rows of
        zero probability are empty. Built from ``B``'s supports (a CSR copy of
        ``B``) and ``T[a]``'s sparse rows, so it costs ``O(nnz)``."""
        import scipy.sparse as sp

        A, O, S = self.shape
        n = B.shape[0]
        Tcat = self.Tcat if self.Tcat is not None else sp.csr_matrix(np.hstack(list(self.T)))
        P = (sp.csr_matrix(B) @ Tcat).tocoo()                            # [n, A S']
        a, s2 = np.divmod(P.col.astype(np.int64), S)
        v = P.data[:, None] * self.O[a, s2]                              # [nnz, O]
        i, o = np.nonzero(v)
        rows = (P.row[i].astype(np.int64) * A + a[i]) * O + o
        return sp.csr_matrix((v[i, o], (rows, s2[i])), shape=(n * A * O, S))


def takes_sparse_form(A: int, S: int, nnz: int) -> bool:
    """Whether a model of ``A`` actions, ``S`` states and ``nnz`` non-zero
    transition entries takes the sparse form (module doc; also any model whose
    dense ``T`` would exceed :data:`HOST_MAX_ELEMENTS`)."""
    return (S > SPARSE_MIN_STATES and nnz <= SPARSE_MAX_DENSITY * A * S * S) or (
        A * S * S > HOST_MAX_ELEMENTS)


def sparse_form(model: Any) -> bool:
    """Whether :func:`host_model` takes the sparse form for ``model`` (its
    linear-algebra interface, within :func:`host_fits`)."""
    A, S = int(model.num_actions), int(model.num_states)
    if hasattr(model, "num_successors"):
        ns, p = np.asarray(model.next_states), np.asarray(model.next_probs)
        nnz = sum(len(np.unique(ns[a][p[a] > 0] + S * np.nonzero(p[a] > 0)[0]))
                  for a in range(A))
    else:
        nnz = int(np.count_nonzero(np.asarray(model.T)))
    return takes_sparse_form(A, S, nnz)


def host_fits(model: Any) -> bool:
    """Whether ``model`` (its linear-algebra interface: a dense ``T`` or
    successor lists) has ``T`` (``A S^2`` dense, ``A S K`` as lists) and ``O``
    (``A S O``) within :data:`HOST_MAX_ELEMENTS` (host side; a model without
    sizes: False)."""
    try:
        A, S, O = int(model.num_actions), int(model.num_states), int(model.num_obs)
    except (AttributeError, TypeError, ValueError):
        return False
    if hasattr(model, "num_successors"):
        t = A * S * int(model.num_successors)
    elif hasattr(model, "T"):
        t = A * S * S
    else:
        return False
    return max(t, A * S * O) <= HOST_MAX_ELEMENTS


def host_model(model: Any) -> HostModel:
    """The :class:`HostModel` of a tabular model (``as_tabular()`` taken where
    needed; dense ``T`` or successor lists), in the sparse form where ``T`` is
    sparse enough (module doc). Raises ``ValueError`` for a model without
    either, or one above :data:`HOST_MAX_ELEMENTS`."""
    model = linear_model(model)
    gamma = check_discount(model, "pbvi")
    if not hasattr(model, "num_successors") and not hasattr(model, "T"):
        raise ValueError(f"backend='numpy' needs a tabular model (a dense T or successor "
                         f"lists); got {type(model).__name__} (use backend='xla' or 'auto')")
    A, S, O = int(model.num_actions), int(model.num_states), int(model.num_obs)
    if not host_fits(model):
        raise ValueError(f"backend='numpy' holds at most HOST_MAX_ELEMENTS = {HOST_MAX_ELEMENTS} "
                         f"entries of T and of O; this model has more (S={S}, A={A}, O={O}); "
                         f"use backend='xla' or 'auto'")
    t = getattr(model, "terminal", None)
    term = np.zeros(S, bool) if t is None else np.asarray(t, bool)
    lists = hasattr(model, "num_successors")
    if lists:
        ns, p = np.asarray(model.next_states), np.asarray(model.next_probs, np.float64)
        R, T = np.asarray(model.R, np.float64), None
    else:
        T = np.asarray(model.T, np.float64)
        R = np.einsum("ast,ast->as", T, np.asarray(model.R, np.float64))
    Om = np.asarray(model.O, np.float64)
    O_t = np.ascontiguousarray(np.swapaxes(Om, 1, 2))
    R, b0 = np.where(term[None], 0.0, R), np.asarray(model.b0, np.float64)
    sparse = sparse_form(model) if lists else takes_sparse_form(A, S, int(np.count_nonzero(T)))
    if not sparse:                        # (SciPy not imported: a small model's solve skips it)
        if lists:
            T = np.zeros((A, S, S))
            np.add.at(T, (np.arange(A)[:, None, None], np.arange(S)[None, :, None], ns), p)
        return HostModel(T, None, None, None, None, None, Om, O_t, R, b0, term, gamma)
    import scipy.sparse as sp

    if lists:
        rows = np.repeat(np.arange(S), ns.shape[2])
        Ts = tuple(sp.csr_matrix((p[a].ravel(), (rows, ns[a].ravel())), shape=(S, S))
                   for a in range(A))                 # duplicates summed; zeros dropped below
    else:
        Ts = tuple(sp.csr_matrix(T[a]) for a in range(A))
    for m in Ts:
        m.eliminate_zeros()
    succ = successor_lists(Ts)
    return HostModel(None, Ts, tuple(m.T.tocsr() for m in Ts), sp.hstack(Ts, format="csr"), succ,
                     None if succ is None else observation_lists(Om), Om, O_t, R, b0, term, gamma)


def successor_lists(Ts: tuple) -> tuple[np.ndarray, np.ndarray] | None:
    """``(states int64[A, S, K], probs float64[A, S, K])``: the rows of the CSR
    matrices ``Ts`` (``A`` of float64[S, S']) as padded lists (padding: state
    ``s``, probability 0), or ``None`` where a row has more than
    :data:`MAX_LIST_SUCCESSORS` entries."""
    K = max(int(np.max(np.diff(m.indptr), initial=0)) for m in Ts)
    if K > MAX_LIST_SUCCESSORS:
        return None
    A, S = len(Ts), Ts[0].shape[0]
    ns = np.broadcast_to(np.arange(S)[:, None], (A, S, max(K, 1))).copy()
    ps = np.zeros((A, S, max(K, 1)))
    for a, m in enumerate(Ts):
        cnt = np.diff(m.indptr)
        row = np.repeat(np.arange(S), cnt)
        slot = np.arange(m.nnz) - np.repeat(m.indptr[:-1], cnt)
        ns[a, row, slot], ps[a, row, slot] = m.indices, m.data
    return ns, ps


def observation_lists(O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(obs int64[A, S', J], probs float64[A, S', J])``: the observations of
    non-zero probability of each ``(a, s')`` of ``O`` float64[A, S', O] (``J``
    the most of any), padded with observation 0 at probability 0."""
    nz = O > 0
    J = max(1, int(nz.sum(axis=-1).max()))
    order = np.argsort(~nz, axis=-1, kind="stable")[..., :J]          # non-zeros first
    p = np.take_along_axis(O, order, axis=-1)
    return np.where(p > 0, order, 0), p
