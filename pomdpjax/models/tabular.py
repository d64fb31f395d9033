"""Tabular (enumerated) POMDPs from arrays.

States, actions and observations are ``int32`` indices. Build one with
:func:`tabular_pomdp`, which validates its arrays and names the offending index
when they are wrong; the :class:`TabularPOMDP` dataclass itself checks only the
discount and the shapes of concrete arrays (not the probabilities), so that it can
be rebuilt from traced leaves inside ``jit`` / ``vmap``. Eager calls of
``transition``, ``observe``, ``reward`` and ``step`` range-check concrete actions
and states.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.protocol import POMDP, check_action, check_index, check_shapes
from pomdpjax.models.specs import Discrete
from pomdpjax.pytree import device_array, pytree_dataclass, static_field
from pomdpjax import sampling

__all__ = ["FiniteModel", "TabularPOMDP", "tabular_pomdp", "tabulate", "validate_distribution"]


def validate_distribution(
    p: np.ndarray, name: str, axis_names: Sequence[str], atol: float = 1e-6
) -> None:
    """Check that ``p`` is non-negative and sums to one over its last axis.

    Raises ``ValueError`` naming ``name``, the first offending index (labelled with
    ``axis_names``) and what was expected.
    """
    p = np.asarray(p, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        idx = tuple(np.argwhere(~np.isfinite(p))[0])
        raise ValueError(f"{name}{_fmt(idx, axis_names)} is {p[idx]}: expected a finite probability")
    if np.any(p < 0):
        idx = tuple(np.argwhere(p < 0)[0])
        raise ValueError(
            f"{name}{_fmt(idx, axis_names)} = {p[idx]:.6g} is negative: expected a probability in [0, 1]"
        )
    sums = p.sum(axis=-1)
    bad = np.abs(sums - 1.0) > atol
    if np.any(bad):
        idx = tuple(np.argwhere(np.atleast_1d(bad))[0]) if sums.ndim else ()
        s = sums[idx] if sums.ndim else float(sums)
        where = _fmt(idx, axis_names[:-1]) if idx else ""
        raise ValueError(
            f"{name}{where} sums to {s:.9g} over {axis_names[-1]}: expected 1 (within {atol:g})"
        )


def _fmt(idx: tuple, axis_names: Sequence[str]) -> str:
    return "[" + ", ".join(f"{n}={int(i)}" for n, i in zip(axis_names, idx)) + "]"


class FiniteModel(POMDP):
    """What every enumerated model (dense :class:`TabularPOMDP`, sparse
    :class:`~pomdpjax.models.sparse.SparseTabularPOMDP`) shares: integer states
    ``0..S-1`` with an initial distribution ``b0[S]``, dense observation
    probabilities ``O[A, S', O]`` and a terminal mask ``terminal[S]``. Subclasses
    add their transition representation and the linear-algebra interface
    (``expected_reward``, ``predict``, ``expect_next``)."""

    b0: jax.Array
    O: jax.Array
    terminal: jax.Array

    @property
    def num_states(self) -> int:
        return self.b0.shape[0]

    @property
    def num_obs(self) -> int:
        return self.O.shape[2]

    @property
    def observation_spec(self) -> Discrete:
        """``Discrete(num_obs)``."""
        return Discrete(self.num_obs)

    def check_state(self, state, name: str = "state") -> None:
        """Raise when a concrete ``state`` is not an index in ``[0, num_states)``."""
        check_index(state, self.num_states, name)

    def init_state(self, key):
        return sampling.categorical(key, self.b0)

    def init_log_prob(self, state):
        return jnp.log(self.b0[state])

    def observe(self, key, next_state, action):
        check_action(action, self.num_actions)
        self.check_state(next_state, "next_state")
        return sampling.categorical(key, self.O[action, next_state])

    def obs_log_prob(self, observation, next_state, action):
        return jnp.log(self.O[action, next_state, observation])

    def is_terminal(self, state):
        return self.terminal[state]

    def enumerate_states(self):
        return jnp.arange(self.num_states, dtype=jnp.int32)

    def as_tabular(self):
        """The model itself: it already offers the tabular interface."""
        return self


@pytree_dataclass
class TabularPOMDP(FiniteModel):
    """A finite POMDP given by arrays.

    Attributes:
      T: float32[A, S, S] transition probabilities ``T[a, s, s']``.
      O: float32[A, S, O] observation probabilities ``O[a, s', o]``.
      R: float32[A, S, S] rewards ``R[a, s, s']``.
      b0: float32[S] initial state distribution.
      terminal: bool[S] terminal states (absorbing for the runner).
      discount: static float in (0, 1].
      state_names, action_names, obs_names: optional static tuples of names.

    The raw constructor checks the discount and the shapes of concrete arrays;
    :func:`tabular_pomdp` also checks every probability row.
    """

    T: jax.Array
    O: jax.Array
    R: jax.Array
    b0: jax.Array
    terminal: jax.Array
    discount: float = static_field()
    state_names: tuple | None = static_field(default=None)
    action_names: tuple | None = static_field(default=None)
    obs_names: tuple | None = static_field(default=None)

    @property
    def num_actions(self) -> int:
        return self.T.shape[0]

    def check_arrays(self) -> None:
        """Shapes of concrete leaves: T, R [A, S, S], O [A, S, O], b0, terminal [S]."""
        check_shapes(type(self).__name__, {
            "T": (self.T, ("A", "S", "S")), "O": (self.O, ("A", "S", "O")),
            "R": (self.R, ("A", "S", "S")), "b0": (self.b0, ("S",)),
            "terminal": (self.terminal, ("S",))})

    def transition(self, key, state, action):
        check_action(action, self.num_actions)
        self.check_state(state)
        return sampling.categorical(key, self.T[action, state])

    def transition_log_prob(self, next_state, state, action):
        return jnp.log(self.T[action, state, next_state])


    def reward(self, state, action, next_state):
        check_action(action, self.num_actions)
        self.check_state(state)
        self.check_state(next_state, "next_state")
        return self.R[action, state, next_state]


    # ----- the linear-algebra interface shared with SparseTabularPOMDP --------
    # Exact beliefs and offline solvers only use these three methods, so any
    # finite model representation that provides them (dense here, sparse
    # successor lists elsewhere) works with them.
    def expected_reward(self) -> jax.Array:
        """float32[A, S]: ``R(a, s) = sum_s' T[a, s, s'] R[a, s, s']``."""
        return jnp.einsum("ast,ast->as", self.T, self.R)

    def predict(self, probs: jax.Array, action: jax.Array) -> jax.Array:
        """float32[S']: ``sum_s probs[s] T[a, s, s']`` for probs float32[S]."""
        return probs @ self.T[action]

    def expect_next(self, values: jax.Array, action: jax.Array) -> jax.Array:
        """float32[..., S]: ``sum_s' T[a, s, s'] values[..., s']`` for values float32[..., S']."""
        return jnp.einsum("st,...t->...s", self.T[action], values)


def tabular_pomdp(
    T: Any,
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
) -> TabularPOMDP:
    """Build a validated :class:`TabularPOMDP`.

    Args:
      T: [A, S, S] transition probabilities ``T[a, s, s']``.
      O: [A, S, O] observation probabilities ``O[a, s', o]``.
      R: [A, S] (``R[a, s]``) or [A, S, S] (``R[a, s, s']``) rewards.
      b0: [S] initial belief.
      discount: in (0, 1].
      terminal: optional bool[S].
      atol: tolerance on row sums.
      renormalize: divide each row by its sum instead of rejecting rows that miss 1
        by more than ``atol`` (negative entries are still an error).

    Raises:
      ValueError: naming the argument, the offending index and what was expected.
    """
    T = np.asarray(T, dtype=np.float64)
    O = np.asarray(O, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    b0 = np.asarray(b0, dtype=np.float64)
    if T.ndim != 3 or T.shape[1] != T.shape[2]:
        raise ValueError(f"T must have shape [A, S, S] (T[a, s, s']), got {T.shape}")
    A, S, _ = T.shape
    if O.ndim != 3 or O.shape[:2] != (A, S):
        raise ValueError(f"O must have shape [A={A}, S={S}, O] (O[a, s', o]), got {O.shape}")
    if R.shape == (A, S):
        R = np.broadcast_to(R[:, :, None], (A, S, S))
    elif R.shape != (A, S, S):
        raise ValueError(f"R must have shape [A={A}, S={S}] or [A={A}, S={S}, S={S}], got {R.shape}")
    if b0.shape != (S,):
        raise ValueError(f"b0 must have shape [S={S}], got {b0.shape}")
    if not np.all(np.isfinite(R)):
        idx = tuple(np.argwhere(~np.isfinite(R))[0])
        raise ValueError(f"R{_fmt(idx, ('a', 's', 's_next'))} is {R[idx]}: expected a finite reward")
    if not (0.0 < float(discount) <= 1.0):
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    if renormalize:
        for arr, name, axes in ((T, "T", ("a", "s", "s_next")), (O, "O", ("a", "s_next", "o"))):
            if np.any(arr < 0):
                validate_distribution(arr, name, axes)  # raises on the negative entry
            sums = arr.sum(-1, keepdims=True)
            if np.any(sums <= 0):
                idx = tuple(np.argwhere(sums[..., 0] <= 0)[0])
                raise ValueError(f"{name}{_fmt(idx, axes)} is all zeros: cannot renormalise")
            arr /= sums
        b0 = b0 / b0.sum()
    validate_distribution(T, "T", ("a", "s", "s_next"), atol)
    validate_distribution(O, "O", ("a", "s_next", "o"), atol)
    validate_distribution(b0, "b0", ("s",), atol)
    if terminal is None:
        terminal = np.zeros(S, dtype=bool)
    terminal = np.asarray(terminal, dtype=bool)
    if terminal.shape != (S,):
        raise ValueError(f"terminal must have shape [S={S}], got {terminal.shape}")
    for names, n, label in ((state_names, S, "state_names"), (action_names, A, "action_names"),
                            (obs_names, O.shape[2], "obs_names")):
        if names is not None and len(names) != n:
            raise ValueError(f"{label} has {len(names)} names, expected {n}")
    return TabularPOMDP(
        T=device_array(T, np.float32),
        O=device_array(O, np.float32),
        R=device_array(R, np.float32),
        b0=device_array(b0, np.float32),
        terminal=device_array(terminal, bool),
        discount=float(discount),
        state_names=tuple(state_names) if state_names is not None else None,
        action_names=tuple(action_names) if action_names is not None else None,
        obs_names=tuple(obs_names) if obs_names is not None else None,
    )


def tabulate(model: POMDP, num_obs: int | None = None) -> TabularPOMDP:
    """Export an enumerable model with explicit log-probabilities to arrays.

    Needs ``enumerate_states()``, ``transition_log_prob``, ``obs_log_prob``,
    ``init_log_prob`` and integer observations ``0..num_obs-1``. States are
    numbered in the order of ``enumerate_states()``.
    """
    states = model.enumerate_states()
    n_obs = num_obs if num_obs is not None else getattr(model, "num_obs", None)
    if n_obs is None:
        raise ValueError("tabulate needs num_obs (observations must be 0..num_obs-1)")
    A = model.num_actions
    actions = jnp.arange(A, dtype=jnp.int32)
    obs = jnp.arange(n_obs, dtype=jnp.int32)

    def per_action(a):
        def row(s):
            t = jax.vmap(lambda s2: model.transition_log_prob(s2, s, a))(states)
            r = jax.vmap(lambda s2: model.reward(s, a, s2))(states)
            return jnp.exp(t), r

        T, R = jax.vmap(row)(states)
        O = jax.vmap(lambda s2: jax.vmap(lambda o: jnp.exp(model.obs_log_prob(o, s2, a)))(obs))(states)
        return T, O, R

    T, O, R = jax.jit(jax.vmap(per_action))(actions)
    b0 = jnp.exp(jax.vmap(model.init_log_prob)(states))
    terminal = jax.vmap(model.is_terminal)(states)
    return tabular_pomdp(np.asarray(T), np.asarray(O), np.asarray(R), np.asarray(b0),
                         model.discount, np.asarray(terminal), atol=1e-4, renormalize=True)
