"""The structure of a tabular model that PBVI's kernels exploit, found on the host
once per solve: actions with the same transitions, observations per state, and
the model as successor lists and predecessor lists (:class:`Predecessors`)."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.sparse import SparseTabularPOMDP, to_sparse
from pomdpjax.pytree import device_array, pytree_dataclass, static_field
from pomdpjax.solvers.alpha import terminal_mask


def observations_per_state(model: Any) -> int | None:
    """The most observations of non-zero probability in any state under any
    action (host side, on a concrete model), when it is at most a quarter of
    ``O``; ``None`` otherwise (the backups then build vectors over every
    observation). A static argument of the backups (:func:`point_backup`):
    TagAvoid 1 of 30, RockSample_7_8 2 of 2 (``None``), Hallway 16 of 21
    (``None``)."""
    O = np.asarray(model.O)
    k = int(np.max(np.sum(O > 0, axis=-1)))
    return k if 4 * k <= O.shape[-1] else None


def transition_groups(model: Any) -> tuple[tuple[int, ...], ...] | None:
    """The actions grouped by identical transition rows (host side, on a concrete
    model), in order of their first action; ``None`` when every action moves the
    state its own way. A static argument of the backups (:func:`point_backup`)."""
    # rows of host copies (indexing the device arrays compiles small programs)
    if hasattr(model, "num_successors"):
        ns, npr = np.asarray(model.next_states), np.asarray(model.next_probs)
        keys = [ns[a].tobytes() + npr[a].tobytes() for a in range(model.num_actions)]
    else:
        T = np.asarray(model.T)
        keys = [T[a].tobytes() for a in range(model.num_actions)]
    groups: dict[bytes, list[int]] = {}
    for a, k in enumerate(keys):
        groups.setdefault(k, []).append(a)
    if len(groups) == model.num_actions:
        return None
    return tuple(tuple(g) for g in groups.values())


@pytree_dataclass
class Predecessors(SparseTabularPOMDP):
    """Successor lists and their transpose, the predecessor lists (PBVI-internal).

    Attributes (besides :class:`~pomdpjax.models.SparseTabularPOMDP`'s):
      prev_states: int32[A, S', D], the states ``s`` with ``T(s' | s, a) > 0``
        (padding points at ``S``, a zero row appended to the values gathered);
      prev_probs: float32[A, S', D], those probabilities (padding is 0).

    Prediction is then a gather, ``p'[s'] = sum_j p[prev[s', j]] w[s', j]``,
    instead of a scatter-add over the successor lists. XLA:CPU's scatter is
    slow where its output leaves the cache: for the predicted supports of
    TagAvoid's trajectory beliefs under its five actions (:func:`widths_of`)
    this gather (in-degree ``D = 6``) is over an order of magnitude faster than
    the scatter. Only for bounded in-degrees (:func:`with_predecessor_lists`).

    ``prev_exact`` False: the lists hold only the transitions between live
    (non-terminal) states, and serve only the backups' predictions of live
    mass (:func:`predict_all` with ``live``); :meth:`predict` is then the
    scatter. RockSample_7_8's terminal states have thousands of predecessors
    and its live states at most 2: with these lists its sweeps (a 1,600-row
    buffer, 256 vectors) are slightly faster than with the scatter."""

    prev_states: Any = None
    prev_probs: Any = None
    prev_exact: bool = static_field(default=True)

    def predict(self, probs: jax.Array, action: jax.Array) -> jax.Array:
        """float32[S']: ``sum_s probs[s] T[a, s, s']`` for probs float32[S] (a
        gather; the scatter of the successor lists without ``prev_exact``)."""
        if not self.prev_exact:
            return SparseTabularPOMDP.predict(self, probs, action)
        return gather_predecessors(self, probs[:, None], action)[:, 0]


def gather_predecessors(model: Predecessors, rows: jax.Array, a) -> jax.Array:
    """float32[S', M]: ``sum_s rows[s] T[a, s, s']`` for rows float32[S, M], by
    gathering rows at the predecessor lists; the sum over them is written out
    term by term (see ``SparseTabularPOMDP.expect_next``)."""
    rows = jnp.concatenate([rows, jnp.zeros((1,) + rows.shape[1:], rows.dtype)])
    idx, w = model.prev_states[a], model.prev_probs[a]               # [S', D]
    out = rows[idx[:, 0]] * w[:, 0, None]
    for j in range(1, idx.shape[-1]):
        out = out + rows[idx[:, j]] * w[:, j, None]
    return out


def predict_at(model: Predecessors, beliefs: jax.Array, a, idx: jax.Array) -> jax.Array:
    """float32[M, K]: ``predict(b, a)[idx]`` for beliefs float32[M, S] and
    states int32[M, K], gathered along the predecessor lists of those states
    only (the sum written out term by term; live lists: as in
    :func:`predict_all` with ``live``)."""
    M = beliefs.shape[0]
    rows = jnp.concatenate([beliefs, jnp.zeros((M, 1), beliefs.dtype)], axis=1)
    prev, w = model.prev_states[a][idx], model.prev_probs[a][idx]      # [M, K, D]
    vals = jnp.take_along_axis(rows, prev.reshape(M, -1), axis=1).reshape(prev.shape)
    out = vals[..., 0] * w[..., 0]
    for j in range(1, prev.shape[-1]):
        out = out + vals[..., j] * w[..., j]
    return out


def with_predecessor_lists(model: Any, max_in: int = 16) -> Any:
    """``model`` (successor lists) as a :class:`Predecessors` when no state has
    more than ``max_in`` distinct predecessors under any action (TagAvoid:
    ``D = 6``), or else when no live state has more than ``max_in`` live
    predecessors (``prev_exact`` False; RockSample_7_8: ``D = 2``); otherwise
    ``model`` itself. Host side, once per solve."""
    if isinstance(model, Predecessors) or not hasattr(model, "num_successors"):
        return model
    lists = predecessor_lists(model, max_in, None)
    exact = lists is not None
    term = np.asarray(terminal_mask(model))
    if not exact and term.any():
        lists = predecessor_lists(model, max_in, term)
    if lists is None:
        return model
    fields = {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}
    return Predecessors(**fields, prev_states=device_array(lists[0], np.int32),
                        prev_probs=device_array(lists[1], np.float32), prev_exact=exact)


def predecessor_lists(model: Any, max_in: int, term: np.ndarray | None):
    """``(int32[A, S, D], float32[A, S, D])`` predecessor lists of the
    successor lists (of the transitions between non-terminal states only, when
    ``term`` bool[S] is given), or ``None`` when some state has more than
    ``max_in`` predecessors under some action."""
    ns, pr = np.asarray(model.next_states), np.asarray(model.next_probs, np.float64)
    A, S, _ = ns.shape
    lists = []
    for a in range(A):
        m = pr[a] > 0
        if term is not None:
            m &= ~term[:, None] & ~term[ns[a]]
        src = np.broadcast_to(np.arange(S)[:, None], ns[a].shape)[m]
        dst, w = ns[a][m], pr[a][m]
        # merge repeated (s, s') pairs, then group by s'
        key, inv = np.unique(dst.astype(np.int64) * S + src, return_inverse=True)
        w = np.bincount(inv, weights=w, minlength=key.size)
        dst, src = key // S, key % S
        counts = np.bincount(dst, minlength=S)
        if counts.max(initial=0) > max_in:
            return None
        lists.append((dst, src, w, counts))
    D = max(1, max(int(c.max(initial=0)) for *_, c in lists))
    prev = np.full((A, S, D), S, np.int32)
    prob = np.zeros((A, S, D), np.float32)
    for a, (dst, src, w, counts) in enumerate(lists):
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(dst.size) - start[dst]          # rank within its group (sorted by s')
        prev[a, dst, pos] = src
        prob[a, dst, pos] = w
    return prev, prob


def with_successor_lists(model: Any, min_states: int = 256, ratio: int = 16) -> Any:
    """``model`` as a :class:`~pomdpjax.models.SparseTabularPOMDP` when it is a
    dense model of at least ``min_states`` states whose rows of ``T`` have at most
    ``S / ratio`` non-zero entries; otherwise ``model`` itself."""
    if hasattr(model, "num_successors") or not hasattr(model, "T"):
        return model
    S = model.num_states
    if S < min_states:
        return model
    k = int(np.max(np.sum(np.asarray(model.T) > 0, axis=-1)))
    if k * ratio > S:
        return model
    return to_sparse(model, K=k)
