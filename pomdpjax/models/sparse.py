"""Tabular POMDPs with sparse transitions: successor lists instead of a dense T.

A dense ``T[A, S, S']`` is quadratic in the number of states: RockSample(7, 8)
flattened from its POMDPX file has 12,800 states and 13 actions, so a dense
float32 T would take 8.5 GB although every row has a single successor. Here each
row ``(a, s)`` keeps its at most ``K`` successors:

* ``next_states[a, s, k]`` (int32) — the k-th successor of ``s`` under ``a``;
* ``next_probs[a, s, k]`` (float32) — its probability; rows are padded with
  probability 0 (padding entries point at ``s`` itself, so every index is valid).

The same successor may appear twice in a row (its probabilities then add up);
:func:`sparse_from_triples` merges duplicates when it packs rows.

Rewards are stored as their expectation ``R[a, s] = sum_s' T(s'|s,a) R(s, a, s')``:
a per-successor reward would cost another ``[A, S, K]`` array and nothing that
plans or updates beliefs needs more than the expectation (the value of a policy
only depends on ``R(a, s)``). The generative ``reward(s, a, s')`` therefore
returns ``R[a, s]`` whatever ``s'`` is; simulated returns have the same
expectation as under the original ``R(s, a, s')`` but not the same variance.

The model provides the linear-algebra interface shared with
:class:`~pomdpjax.models.tabular.TabularPOMDP` (``expected_reward``, ``predict``,
``expect_next``, ``O``, ``b0``, ``terminal``, ``num_states``, ``num_obs``), so
exact :class:`~pomdpjax.beliefs.Histogram` beliefs and offline solvers written
against that interface work on either, and the generative protocol, so the
episode runner and the particle filters work too.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.protocol import check_action, check_shapes
from pomdpjax.models.tabular import (FiniteModel, TabularPOMDP, _fmt, tabular_pomdp,
                                     validate_distribution)
from pomdpjax.pytree import device_array, pytree_dataclass, static_field
from pomdpjax import sampling

#: Successor counts up to which :meth:`SparseTabularPOMDP.expect_next` writes
#: its sum out term by term (see there).
_UNROLL_SUCCESSORS = 16

__all__ = ["SparseTabularPOMDP", "sparse_tabular_pomdp", "sparse_from_triples", "to_sparse",
           "tabulate_sparse"]


@pytree_dataclass
class SparseTabularPOMDP(FiniteModel):
    """A finite POMDP whose transitions are lists of at most ``K`` successors.

    Attributes:
      next_states: int32[A, S, K] successor indices (padding points at ``s``).
      next_probs: float32[A, S, K] their probabilities (padding is 0); each row
        ``next_probs[a, s]`` sums to one.
      O: float32[A, S', O] observation probabilities ``O[a, s', o]`` (dense).
      R: float32[A, S] expected immediate reward ``R(a, s)`` (the per-successor
        reward ``R(s, a, s')`` is folded into its expectation over ``s'``).
      b0: float32[S] initial state distribution.
      terminal: bool[S] terminal states (absorbing for the runner).
      discount: static float in (0, 1].
      state_names, action_names, obs_names: optional static tuples of names.

    The raw constructor checks the discount and the shapes of concrete arrays;
    :func:`sparse_tabular_pomdp` also checks indices and probability rows.
    """

    next_states: jax.Array
    next_probs: jax.Array
    O: jax.Array
    R: jax.Array
    b0: jax.Array
    terminal: jax.Array
    discount: float = static_field()
    state_names: tuple | None = static_field(default=None)
    action_names: tuple | None = static_field(default=None)
    obs_names: tuple | None = static_field(default=None)

    # ----- sizes ---------------------------------------------------------------
    @property
    def num_actions(self) -> int:
        return self.next_states.shape[0]


    @property
    def num_successors(self) -> int:
        """K, the length of every successor list."""
        return self.next_states.shape[2]

    def check_arrays(self) -> None:
        """Shapes of concrete leaves: next_states, next_probs [A, S, K], O [A, S, O],
        R [A, S], b0 and terminal [S]."""
        check_shapes(type(self).__name__, {
            "next_states": (self.next_states, ("A", "S", "K")),
            "next_probs": (self.next_probs, ("A", "S", "K")), "O": (self.O, ("A", "S", "O")),
            "R": (self.R, ("A", "S")), "b0": (self.b0, ("S",)), "terminal": (self.terminal, ("S",))})


    # ----- generative protocol -------------------------------------------------

    def transition(self, key, state, action):
        check_action(action, self.num_actions)
        self.check_state(state)
        k = sampling.categorical(key, self.next_probs[action, state])
        return self.next_states[action, state, k].astype(jnp.int32)

    def transition_log_prob(self, next_state, state, action):
        hit = self.next_states[action, state] == next_state
        return jnp.log(jnp.sum(jnp.where(hit, self.next_probs[action, state], 0.0)))


    def reward(self, state, action, next_state):
        """``R[a, s]``: the expected reward (``next_state`` is unused, see the module doc)."""
        check_action(action, self.num_actions)
        self.check_state(state)
        del next_state
        return self.R[action, state]


    def as_tabular(self):
        """The model itself: it already offers the tabular linear-algebra interface.

        Use :meth:`to_dense` for a :class:`TabularPOMDP` with an explicit ``T``.
        """
        return self

    # ----- the linear-algebra interface shared with TabularPOMDP ---------------
    def expected_reward(self) -> jax.Array:
        """float32[A, S]: ``R(a, s)`` (stored as such)."""
        return self.R

    def predict(self, probs: jax.Array, action: jax.Array) -> jax.Array:
        """float32[S']: ``sum_s probs[s] T[a, s, s']`` for probs float32[S] (scatter-add).

        ``action`` may be traced; ``vmap`` over ``probs`` and/or ``action`` works.
        """
        idx = self.next_states[action]                       # [S, K]
        mass = probs[:, None] * self.next_probs[action]      # [S, K]
        return jnp.zeros(probs.shape[-1:], mass.dtype).at[idx.reshape(-1)].add(mass.reshape(-1))

    def expect_next(self, values: jax.Array, action: jax.Array) -> jax.Array:
        """float32[..., S]: ``sum_s' T[a, s, s'] values[..., s']`` for values float32[..., S'] (gather).

        With at least 64 rows of leading axes, the values are gathered as rows of
        ``values.T`` (float32[S', R]): XLA:CPU gathers rows about 5x faster than
        along the minor axis (the fast informed bound's ``[O, A', S']`` values on
        TagAvoid: 10 ms -> 1.8 ms per action); with fewer the transposes cost more
        than they save (PBVI's 16-32-belief backups on RockSample_7_8).

        With 2 to 16 successors the sum over them is written out term by term. As
        a multiply-and-reduce, XLA:CPU (jaxlib 0.10) hands it to its YNNPACK
        library, which was 17x slower on PBVI's per-belief expectations (32 rows
        of TagAvoid, 870 states, five successors, each row with its own action:
        7.4 ms -> 0.42 ms) and 2x slower on 150 rows (1.9 -> 1.0 ms). With one
        successor (RockSample) there is no sum, and the row gather stays faster
        (150 rows: 3.4 ms against 5.0 ms written out)."""
        ns, p = self.next_states[action], self.next_probs[action]       # [S, K]
        if 2 <= ns.shape[-1] <= _UNROLL_SUCCESSORS:
            out = jnp.take(values, ns[:, 0], axis=-1) * p[:, 0]
            for k in range(1, ns.shape[-1]):
                out = out + jnp.take(values, ns[:, k], axis=-1) * p[:, k]
            return out
        lead = values.shape[:-1]
        if math.prod(lead) < 64:
            return jnp.sum(jnp.take(values, ns, axis=-1) * p, axis=-1)
        vt = values.reshape(-1, values.shape[-1]).T                      # [S', R]
        out = jnp.einsum("skr,sk->sr", vt[ns], p)                        # [S, R]
        return out.T.reshape(lead + (ns.shape[0],))

    # ----- conversions -----------------------------------------------------------
    def to_dense(self) -> TabularPOMDP:
        """The same model with a dense ``T[A, S, S']`` (``R[a, s, s'] = R[a, s]``).

        Raises ``ValueError`` when the dense arrays would exceed 2**28 entries.
        """
        A, S, K = self.next_states.shape
        if A * S * S > 2**28:
            raise ValueError(f"to_dense: T[A={A}, S={S}, S={S}] has {A * S * S:,} entries, "
                             "more than 2**28; keep the sparse model")
        ns = np.asarray(self.next_states)
        T = np.zeros((A, S, S), np.float64)
        a_idx, s_idx, _ = np.indices(ns.shape)
        np.add.at(T, (a_idx.ravel(), s_idx.ravel(), ns.ravel()),
                  np.asarray(self.next_probs, np.float64).ravel())
        R = np.broadcast_to(np.asarray(self.R, np.float64)[:, :, None], (A, S, S))
        return tabular_pomdp(T, np.asarray(self.O, np.float64), R, np.asarray(self.b0, np.float64),
                             self.discount, np.asarray(self.terminal), atol=1e-5,
                             state_names=self.state_names, action_names=self.action_names,
                             obs_names=self.obs_names)


def sparse_tabular_pomdp(
    next_states: Any,
    next_probs: Any,
    O: Any,
    R: Any,
    b0: Any,
    discount: float,
    terminal: Any = None,
    *,
    state_names: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
    obs_names: Sequence[str] | None = None,
    atol: float = 1e-6,
    renormalize: bool = False,
) -> SparseTabularPOMDP:
    """Build a validated :class:`SparseTabularPOMDP`.

    Args:
      next_states: int[A, S, K] successor indices in ``[0, S)``.
      next_probs: [A, S, K] their probabilities (padding 0); rows sum to one.
      O: [A, S, O] observation probabilities ``O[a, s', o]``.
      R: [A, S] expected rewards ``R(a, s)``.
      b0: [S] initial belief.
      discount: in (0, 1].
      terminal: optional bool[S].
      atol: tolerance on row sums.
      renormalize: divide each row by its sum instead of rejecting rows that miss 1
        by more than ``atol`` (negative entries and all-zero rows are still errors).

    Raises:
      ValueError: naming the argument, the offending index and what was expected.
    """
    ns = np.asarray(next_states)
    P = np.asarray(next_probs, dtype=np.float64)
    O = np.asarray(O, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    b0 = np.asarray(b0, dtype=np.float64)
    if ns.ndim != 3:
        raise ValueError(f"next_states must have shape [A, S, K], got {ns.shape}")
    if not np.issubdtype(ns.dtype, np.integer):
        raise TypeError(f"next_states must hold integer state indices, got dtype {ns.dtype}")
    A, S, K = ns.shape
    if P.shape != (A, S, K):
        raise ValueError(f"next_probs must have shape [A={A}, S={S}, K={K}] like next_states, got {P.shape}")
    bad = (ns < 0) | (ns >= S)
    if np.any(bad):
        idx = tuple(np.argwhere(bad)[0])
        raise ValueError(f"next_states{_fmt(idx, ('a', 's', 'k'))} = {int(ns[idx])} is out of range: "
                         f"expected a state index in [0, {S})")
    if O.ndim != 3 or O.shape[:2] != (A, S):
        raise ValueError(f"O must have shape [A={A}, S={S}, O] (O[a, s', o]), got {O.shape}")
    if R.shape != (A, S):
        raise ValueError(f"R must have shape [A={A}, S={S}] (expected reward R(a, s)), got {R.shape}")
    if b0.shape != (S,):
        raise ValueError(f"b0 must have shape [S={S}], got {b0.shape}")
    if not np.all(np.isfinite(R)):
        idx = tuple(np.argwhere(~np.isfinite(R))[0])
        raise ValueError(f"R{_fmt(idx, ('a', 's'))} is {R[idx]}: expected a finite reward")
    if not (0.0 < float(discount) <= 1.0):
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    axes = {"next_probs": ("a", "s", "k"), "O": ("a", "s_next", "o"), "b0": ("s",)}
    if renormalize:
        arrs = {"next_probs": P, "O": O, "b0": b0}
        for name, arr in arrs.items():
            if np.any(arr < 0):
                validate_distribution(arr, name, axes[name])  # raises on the negative entry
            sums = arr.sum(-1, keepdims=True)
            if np.any(sums <= 0):
                idx = tuple(np.argwhere(sums[..., 0] <= 0)[0]) if sums.ndim > 1 else ()
                raise ValueError(f"{name}{_fmt(idx, axes[name])} is all zeros: cannot renormalise")
            arr /= sums
    validate_distribution(P, "next_probs", axes["next_probs"], atol)
    validate_distribution(O, "O", axes["O"], atol)
    validate_distribution(b0, "b0", axes["b0"], atol)
    if terminal is None:
        terminal = np.zeros(S, dtype=bool)
    terminal = np.asarray(terminal, dtype=bool)
    if terminal.shape != (S,):
        raise ValueError(f"terminal must have shape [S={S}], got {terminal.shape}")
    for names, n, label in ((state_names, S, "state_names"), (action_names, A, "action_names"),
                            (obs_names, O.shape[2], "obs_names")):
        if names is not None and len(names) != n:
            raise ValueError(f"{label} has {len(names)} names, expected {n}")
    # Padding (probability 0) points at the row's own state: harmless and canonical.
    ns = np.where(P > 0, ns, np.arange(S)[None, :, None])
    return SparseTabularPOMDP(
        next_states=device_array(ns, np.int32),
        next_probs=device_array(P, np.float32),
        O=device_array(O, np.float32),
        R=device_array(R, np.float32),
        b0=device_array(b0, np.float32),
        terminal=device_array(terminal, bool),
        discount=float(discount),
        state_names=tuple(state_names) if state_names is not None else None,
        action_names=tuple(action_names) if action_names is not None else None,
        obs_names=tuple(obs_names) if obs_names is not None else None,
    )


def sparse_from_triples(
    num_actions: int,
    num_states: int,
    a: Any,
    s: Any,
    s_next: Any,
    p: Any,
    K: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pack COO transition entries into padded successor lists (vectorised numpy).

    Entries with the same ``(a, s, s_next)`` are summed; zero-probability entries
    are dropped. Rows with no entry get a single padding slot (probability 0),
    which :func:`sparse_tabular_pomdp` then reports as a row summing to 0.

    Args:
      num_actions, num_states: A and S.
      a, s, s_next: int arrays [N] of indices.
      p: float array [N] of probabilities.
      K: list length; default the longest row. Must be at least that.

    Returns:
      ``(next_states int32[A, S, K], next_probs float64[A, S, K])``.
    """
    A, S = int(num_actions), int(num_states)
    a = np.asarray(a, np.int64).ravel()
    s = np.asarray(s, np.int64).ravel()
    s2 = np.asarray(s_next, np.int64).ravel()
    p = np.asarray(p, np.float64).ravel()
    if not (a.shape == s.shape == s2.shape == p.shape):
        raise ValueError(f"a, s, s_next and p must have the same length, got "
                         f"{a.shape}, {s.shape}, {s2.shape}, {p.shape}")
    for name, arr, n in (("a", a, A), ("s", s, S), ("s_next", s2, S)):
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            i = int(np.argmax((arr < 0) | (arr >= n)))
            raise ValueError(f"{name}[{i}] = {int(arr[i])} is out of range: expected [0, {n})")
    keep = p != 0
    a, s, s2, p = a[keep], s[keep], s2[keep], p[keep]
    key = (a * S + s) * S + s2
    uniq, inv = np.unique(key, return_inverse=True)
    probs = np.bincount(inv, weights=p, minlength=uniq.size)
    row = uniq // S                       # a * S + s, sorted
    col = uniq % S
    counts = np.bincount(row, minlength=A * S)
    need = max(int(counts.max()) if counts.size else 0, 1)
    if K is None:
        K = need
    elif K < need:
        r = int(np.argmax(counts))
        raise ValueError(f"K={K} is too small: row (a={r // S}, s={r % S}) has {need} successors")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(uniq.size) - starts[row]
    ns = np.broadcast_to(np.arange(S, dtype=np.int32)[None, :, None], (A, S, K)).copy()
    P = np.zeros((A, S, K), np.float64)
    ns.reshape(A * S, K)[row, pos] = col
    P.reshape(A * S, K)[row, pos] = probs
    return ns, P


def to_sparse(model: TabularPOMDP, K: int | None = None) -> SparseTabularPOMDP:
    """Convert a dense :class:`TabularPOMDP` to successor lists.

    ``K`` defaults to the largest number of non-zero entries in a row of ``T``;
    a smaller ``K`` is an error (it would drop probability mass). ``R(s, a, s')``
    is folded into ``R(a, s)`` (``model.expected_reward()``).
    """
    T = np.asarray(model.T, np.float64)
    A, S, _ = T.shape
    # the non-zero entries in row-major order: each row's successors ascending
    # (a stable argsort of every row took 18 of TagAvoid's 43 ms here)
    a_i, s_i, t_i = np.nonzero(T > 0)
    row = a_i * S + s_i
    counts = np.bincount(row, minlength=A * S)
    need = max(int(counts.max()) if counts.size else 0, 1)
    if K is None:
        K = need
    elif K < need:
        a, s = np.unravel_index(int(np.argmax(counts)), (A, S))
        raise ValueError(f"K={K} is too small: T[a={a}, s={s}] has {need} non-zero successors")
    pos = np.arange(row.size) - (np.cumsum(counts) - counts)[row]
    order = np.broadcast_to(np.arange(S)[None, :, None], (A, S, K)).copy()   # padding: s
    probs = np.zeros((A, S, K), np.float64)
    order.reshape(A * S, K)[row, pos] = t_i
    probs.reshape(A * S, K)[row, pos] = T[a_i, s_i, t_i]
    R = np.einsum("ast,ast->as", T, np.asarray(model.R, np.float64))
    return sparse_tabular_pomdp(order, probs, np.asarray(model.O, np.float64), R,
                                np.asarray(model.b0, np.float64), model.discount,
                                np.asarray(model.terminal), atol=1e-5,
                                state_names=model.state_names, action_names=model.action_names,
                                obs_names=model.obs_names)


def tabulate_sparse(model: Any, num_obs: int | None = None, *, atol: float = 1e-4,
                    chunk: int = 65536) -> SparseTabularPOMDP:
    """Export an enumerable model to successor lists without any ``S x S`` array.

    The model lists each row's successors itself, so the export costs
    ``O(A S K)`` time and memory (RockSample(11, 11): 247,809 states, one
    successor each) where :func:`~pomdpjax.models.tabular.tabulate` builds a
    dense ``[A, S, S]`` ``T``.

    Needs ``enumerate_states()`` (a state pytree with leading axis ``S``),
    ``state_index(state)`` (its inverse), ``transition_support(state, action) ->
    (next_states, probs)`` (a state pytree with leading axis ``K`` and float32[K]
    probabilities summing to one, zeros for padding), ``reward``,
    ``obs_log_prob`` over integer observations ``0..num_obs-1``,
    ``init_log_prob`` and ``is_terminal``. States are numbered in the order of
    ``enumerate_states()``; ``R[a, s]`` is the expectation of ``reward(s, a, s')``
    over the successors.

    Args:
      model: the model.
      num_obs: number of observations (default ``model.num_obs``).
      atol: tolerance on the probability rows (checked by
        :func:`sparse_tabular_pomdp`; rows within it are renormalised).
      chunk: states per compiled call (bounds the peak memory of the export).

    Raises:
      ValueError: num_obs missing; a row that is not a distribution, or a
        successor that ``state_index`` maps out of range (naming the entry).
      AttributeError: naming the method the model lacks.
    """
    for name in ("enumerate_states", "state_index", "transition_support", "obs_log_prob",
                 "init_log_prob", "reward", "is_terminal"):
        if not hasattr(model, name):
            raise AttributeError(f"tabulate_sparse needs model.{name}(); "
                                 f"{type(model).__name__} has none")
    n_obs = num_obs if num_obs is not None else getattr(model, "num_obs", None)
    if n_obs is None:
        raise ValueError("tabulate_sparse needs num_obs (observations must be 0..num_obs-1)")
    states = model.enumerate_states()
    S = int(jax.tree_util.tree_leaves(states)[0].shape[0])
    rows = jax.jit(functools.partial(_sparse_rows, model, int(n_obs)))
    parts = [rows(jax.tree_util.tree_map(lambda x: x[i:i + chunk], states))
             for i in range(0, S, chunk)]               # a few calls: bounded memory
    cat = lambda j, axis: np.concatenate([np.asarray(p[j]) for p in parts], axis=axis)  # noqa: E731
    ns, P, O, R = (cat(j, 1) for j in range(4))          # [A, S, ...]: states on axis 1
    b0, term = cat(4, 0), cat(5, 0)
    return sparse_tabular_pomdp(ns, P, O, R, b0, model.discount, term, atol=atol,
                                renormalize=True)


def _sparse_rows(model: Any, n_obs: int, states: Any) -> tuple:
    """The export's arrays for a chunk of ``C`` states: next_states int32[A, C, K],
    next_probs [A, C, K], O [A, C, O], R [A, C], b0 [C], terminal bool[C]."""
    actions = jnp.arange(model.num_actions, dtype=jnp.int32)
    obs = jnp.arange(n_obs, dtype=jnp.int32)

    def row(s, a):
        nxt, p = model.transition_support(s, a)
        r = jax.vmap(lambda s2: model.reward(s, a, s2))(nxt)
        idx = jax.vmap(model.state_index)(nxt)
        o = jnp.exp(jax.vmap(lambda o_: model.obs_log_prob(o_, s, a))(obs))
        p = jnp.asarray(p, jnp.float32)
        return idx, p, o, jnp.sum(p * r)

    per_action = jax.vmap(jax.vmap(row, (0, None)), (None, 0))   # [A, C, ...]
    ns, P, O, R = per_action(states, actions)
    b0 = jnp.exp(jax.vmap(model.init_log_prob)(states))
    return ns, P, O, R, b0, jax.vmap(model.is_terminal)(states)
