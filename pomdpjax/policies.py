"""Planners: a bundle of pure functions built by a factory (as optax builds an
optimizer), and the baseline policies.

A :class:`Planner` has three functions::

    init(key, model, belief)                                    -> state
    plan(key, model, belief, state)                             -> (action, state, info)
    update(key, model, belief, state, action, observation)      -> (belief, state)

``update`` owns the belief update, because some planners (POMCP) produce the next
belief themselves; :func:`belief_update` is the default that calls
``belief.update``. ``info`` is a pytree of diagnostics (the episode runner keeps
only its scalar leaves).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Planner", "belief_update", "random_policy", "fixed_sequence_policy",
           "belief_policy", "legal_uniform_action"]


@dataclasses.dataclass(frozen=True, eq=False)
class Planner:
    """A planner: ``init``, ``plan``, ``update`` (pure functions) and a name.

    Planners are static configuration: pass them to ``jit`` by closure or as
    static arguments. Equality is identity, so the same planner never retraces.
    """

    init: Callable[..., Any]
    plan: Callable[..., tuple[Any, Any, Any]]
    update: Callable[..., tuple[Any, Any]]
    name: str = "planner"


def belief_update(key, model, belief, state, action, observation):
    """Default ``Planner.update``: ``belief.update``; the planner state is kept."""
    return belief.update(key, model, action, observation), state


def _no_state(key, model, belief):
    del key, model, belief
    return ()


def legal_uniform_action(key: jax.Array, mask: jax.Array) -> jax.Array:
    """int32 draw, uniform over the ``True`` entries of ``mask`` (bool[A])."""
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


def random_policy(update_belief: bool = False) -> Planner:
    """Uniformly random over the legal actions of a state sampled from the belief.

    Args:
      update_belief: keep the belief up to date (costs an update per step); off by
        default, since the random policy does not read it.
    """

    def plan(key, model, belief, state):
        k_s, k_a = jax.random.split(key)
        mask = model.legal_actions(belief.sample(k_s))
        return legal_uniform_action(k_a, mask), state, {}

    def update(key, model, belief, state, action, observation):
        if update_belief:
            return belief.update(key, model, action, observation), state
        return belief, state

    return Planner(_no_state, plan, update, "random")


def fixed_sequence_policy(actions: Sequence[int], repeat: bool = True) -> Planner:
    """Play ``actions`` in order; then start over (``repeat``) or hold the last one.

    The planner state is the step counter (int32). The belief is updated as usual.
    """
    seq = np.asarray(actions, dtype=np.int32)
    if seq.ndim != 1 or seq.size == 0:
        raise ValueError(f"actions must be a non-empty 1-D sequence of ints, got shape {seq.shape}")
    table = jnp.asarray(seq)
    n = seq.size

    def init(key, model, belief):
        if np.any((seq < 0) | (seq >= model.num_actions)):
            i = int(np.argwhere((seq < 0) | (seq >= model.num_actions))[0, 0])
            raise ValueError(f"actions[{i}]={int(seq[i])} is out of range: expected an integer "
                             f"in [0, {model.num_actions})")
        return jnp.zeros((), jnp.int32)

    def plan(key, model, belief, t):
        i = t % n if repeat else jnp.minimum(t, n - 1)
        return table[i], t + 1, {}

    return Planner(init, plan, belief_update, "fixed")


def belief_policy(fn: Callable[[jax.Array, Any], jax.Array], name: str = "belief_fn") -> Planner:
    """A policy from a user function ``fn(key, belief) -> int32 action``."""

    def plan(key, model, belief, state):
        return jnp.asarray(fn(key, belief), jnp.int32), state, {}

    return Planner(_no_state, plan, belief_update, name)
