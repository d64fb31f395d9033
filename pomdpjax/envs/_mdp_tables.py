"""Leaf values and rollout policies read from a fully observable MDP's tables.

The continuous problems whose states enumerate (Laser Tag, Sub Hunt) solve their
MDP once (``mdp_q_values``) and hand the widening solvers a table lookup; each
problem supplies ``lookup(table, state)``, the entry of ``table`` for ``state``
through its own state index.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

Lookup = Callable[[jax.Array, Any], jax.Array]


def table_leaf(values: jax.Array, lookup: Lookup,
               is_terminal: Callable[[Any], jax.Array]) -> Callable:
    """``(state, steps_left) -> float32``: ``lookup(values, state)``, 0 where
    ``is_terminal(state)`` (``steps_left`` ignored, as POMCPOW.jl's ``FOValue``),
    for the widening solvers' ``leaf_value`` setting."""

    def leaf(state: Any, steps_left: jax.Array) -> jax.Array:
        del steps_left
        return jnp.where(is_terminal(state), 0.0, lookup(values, state)).astype(jnp.float32)
    return leaf


def table_policy(q: jax.Array, lookup: Lookup) -> Callable:
    """``(key, state) -> int32 action``: greedy on ``q`` (actions on its last axis;
    ties to the lowest action; ``key`` unused: the QMDP policy on a known state),
    for ``rollout_policy``. The greedy table is held as int8."""
    greedy = jnp.argmax(q, axis=-1).astype(jnp.int8)

    def policy(key: jax.Array, state: Any) -> jax.Array:
        del key
        return lookup(greedy, state).astype(jnp.int32)
    return policy
