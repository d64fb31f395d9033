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
from jax.extend import core as jcore

from pomdpjax.models.protocol import model_action_spec
from pomdpjax.models.specs import Box
from pomdpjax.sampling import pick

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
    """int32 draw, uniform over the ``True`` entries of ``mask`` (bool[A]).

    One uniform ``u ~ U[0, 1)`` picks the ``floor(u * count)``-th legal action
    (:func:`pomdpjax.sampling.pick`). This spends one 32-bit random word per draw,
    where a Gumbel ``categorical`` spends ``A``. With no legal action at all it
    returns 0.
    """
    return pick(jax.random.uniform(key), mask)


def _depends_on_state(fn: Callable[[Any], Any], state_example: Any) -> bool:
    """Whether ``fn(state)``'s output may depend on ``state`` (conservative).

    Traces ``fn`` to a jaxpr and propagates dependence forward from its inputs; an
    equation with any state-dependent input taints all its outputs (nested
    control flow included), so ``False`` is a proof of independence. Values the
    function closes over (model parameters, even traced ones) are constants here.
    Any failure to trace answers ``True``.
    """
    try:
        closed = jax.make_jaxpr(fn)(state_example)
    except Exception:  # noqa: BLE001 - conservative fallback: treat as dependent
        return True
    jaxpr = closed.jaxpr
    tainted = {id(v) for v in jaxpr.invars}
    for eqn in jaxpr.eqns:
        if any(isinstance(v, jcore.Var) and id(v) in tainted for v in eqn.invars):
            tainted.update(id(v) for v in eqn.outvars)
    return any(isinstance(v, jcore.Var) and id(v) in tainted for v in jaxpr.outvars)


def _zeros_like_shape(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), tree)


def _uniform_box(key: jax.Array, spec: Box) -> jax.Array:
    """A uniform draw in a bounded :class:`Box` (``TypeError`` for an unbounded one)."""
    low, high = np.asarray(spec.low_array), np.asarray(spec.high_array)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise TypeError(f"random_policy needs a bounded action space, got {spec}")
    u = jax.random.uniform(key, tuple(spec.shape), jnp.float32)
    return (jnp.asarray(low) + u * (jnp.asarray(high) - jnp.asarray(low))).astype(spec.dtype)


def random_policy(update_belief: bool = False) -> Planner:
    """Uniformly random over the legal actions of a state sampled from the belief;
    for a model with continuous (:class:`~pomdpjax.models.specs.Box`) actions, a
    uniform draw in the box.

    When the model's ``legal_actions`` does not depend on the state (checked once,
    at trace time, on its jaxpr: see :func:`_depends_on_state`) the belief is not
    sampled at all and the mask is a constant: same action distribution, one
    random word per step instead of a state draw plus a mask evaluation. Otherwise
    a state is drawn from the belief and its mask is used.

    Args:
      update_belief: keep the belief up to date (costs an update per step); off by
        default, since the random policy does not read it.
    """

    def plan(key, model, belief, state):
        spec = model_action_spec(model)
        if isinstance(spec, Box):
            return _uniform_box(key, spec), state, {}
        state_shape = jax.eval_shape(belief.sample, key)
        if _depends_on_state(model.legal_actions, state_shape):
            k_s, k_a = jax.random.split(key)
            mask = model.legal_actions(belief.sample(k_s))
        else:
            k_a = key
            mask = model.legal_actions(_zeros_like_shape(state_shape))
        return legal_uniform_action(k_a, mask), state, {}

    def update(key, model, belief, state, action, observation):
        if update_belief:
            return belief.update(key, model, action, observation), state
        return belief, state

    return Planner(_no_state, plan, update, "random")


def fixed_sequence_policy(actions: Any, repeat: bool = True) -> Planner:
    """Play ``actions`` in order; then start over (``repeat``) or hold the last one.

    Args:
      actions: int[T] action indices for a model with discrete actions, or
        float[T, *shape] continuous actions for a model whose ``action_spec`` is a
        :class:`~pomdpjax.models.specs.Box` (a jax array, possibly traced: the
        return of an episode is then differentiable with respect to it).
      repeat: start over after the last action (else hold it).

    The planner state is the step counter (int32). The belief is updated as usual.
    ``init`` checks concrete actions against the model's action spec.
    """
    table = jnp.asarray(actions)
    if table.ndim == 0 or table.shape[0] == 0:
        raise ValueError(f"actions must be a non-empty sequence of actions, got shape "
                         f"{table.shape}")
    discrete = jnp.issubdtype(table.dtype, jnp.integer)
    if discrete and table.ndim != 1:
        raise ValueError(f"actions must be a 1-D sequence of ints, got shape {table.shape}")
    n = table.shape[0]

    def init(key, model, belief):
        spec = model_action_spec(model)
        if spec is not None and not isinstance(actions, jax.core.Tracer):
            _check_sequence(np.asarray(table), spec)
        return jnp.zeros((), jnp.int32)

    def plan(key, model, belief, t):
        i = t % n if repeat else jnp.minimum(t, n - 1)
        return table[i], t + 1, {}

    return Planner(init, plan, belief_update, "fixed")


def _check_sequence(seq: np.ndarray, spec: Any) -> None:
    """Raise on the first action of ``seq`` (leading axis T) outside ``spec``
    (numpy only: ``init`` may run while a program is traced)."""
    if isinstance(spec, Box):
        if seq.shape[1:] != tuple(spec.shape):
            raise ValueError(f"actions must have shape [T, {', '.join(map(str, spec.shape))}] "
                             f"for the action space {spec}, got {seq.shape}")
        flat = seq.reshape(seq.shape[0], -1)
        low = np.asarray(spec.low_array).reshape(-1)
        high = np.asarray(spec.high_array).reshape(-1)
        bad = np.flatnonzero(~np.all((flat >= low) & (flat <= high), axis=1))
        if bad.size:
            raise ValueError(f"actions[{int(bad[0])}] = {seq[bad[0]].tolist()} is outside the "
                             f"action space {spec}")
        return
    if not np.issubdtype(seq.dtype, np.integer):
        raise TypeError(f"actions must be integer action indices for {spec}, got dtype {seq.dtype}")
    bad = np.flatnonzero((seq < 0) | (seq >= spec.n))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"actions[{i}]={int(seq[i])} is out of range: expected an integer in "
                         f"[0, {spec.n})")


def belief_policy(fn: Callable[[jax.Array, Any], jax.Array], name: str = "belief_fn") -> Planner:
    """A policy from a user function ``fn(key, belief) -> action`` (an integer
    action for discrete models: the episode runner refuses any other dtype)."""

    def plan(key, model, belief, state):
        return jnp.asarray(fn(key, belief)), state, {}

    return Planner(_no_state, plan, belief_update, name)
