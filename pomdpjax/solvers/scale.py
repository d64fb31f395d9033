"""The reward scale of a model, for choosing a tree search's exploration constant.

UCB1 adds ``c sqrt(log(N + 1) / n)`` to Q-values measured in the model's reward
units, so ``c`` only means something relative to the spread of the rewards.
:func:`reward_range` gives that spread, :func:`auto_exploration_const` turns it into
a constant: ``c = scale * (R_max - R_min)`` (Tiger: ``10 - (-100) = 110``).

How the range is found:

* **exact** for finite models: a :class:`~pomdpjax.models.tabular.TabularPOMDP`
  (its ``R[a, s, s']`` over the transitions with ``T[a, s, s'] > 0`` from
  non-terminal states), a :class:`~pomdpjax.models.sparse.SparseTabularPOMDP`
  (its expected rewards ``R[a, s]`` of non-terminal states: the spread of the
  expectations, which is at most that of the per-successor rewards), and any model
  that enumerates at most ``max_states`` states and has ``transition_log_prob``
  (every ``R(s, a, s')`` with ``s`` non-terminal, ``a`` legal in ``s`` and ``s'``
  reachable);
* **an estimate** otherwise: the smallest and largest reward met in
  ``num_rollouts`` random walks of ``horizon`` steps from ``model.init_state``
  (uniform over the legal actions, stopping at terminal states), drawn with an
  explicit ``key``. Rewards that random walks do not reach (a rare jackpot deep in
  the problem) are missed, so the estimate may be narrower than the true range.

Example::

    from pomdpjax.solvers.scale import auto_exploration_const, reward_range
    reward_range(pj.make("tiger"))                                  # (-100.0, 10.0)
    c = auto_exploration_const(pj.make("rocksample-7-8"), jax.random.key(0))
    planner = pouct(1000, max_depth=3, exploration_const=c)
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.base import check_key
from pomdpjax.policies import legal_uniform_action

__all__ = ["reward_range", "auto_exploration_const"]

#: Largest enumerated state count for which :func:`reward_range` computes the exact
#: range of a generative model (``A * S * S`` reward evaluations).
MAX_EXACT_STATES = 2048


def _tabular_range(model: Any) -> tuple[float, float] | None:
    """Exact range of a dense or sparse tabular model, ``None`` for other models."""
    R = getattr(model, "R", None)
    terminal = getattr(model, "terminal", None)
    if R is None or terminal is None:
        return None
    R = np.asarray(R, np.float64)
    live = ~np.asarray(terminal, bool)
    if getattr(model, "T", None) is not None and R.ndim == 3:          # dense R[a, s, s']
        mask = (np.asarray(model.T) > 0) & live[None, :, None]
    elif R.ndim == 2:                                                   # sparse R[a, s]
        mask = np.broadcast_to(live[None, :], R.shape)
    else:
        return None
    if not mask.any():
        return 0.0, 0.0
    vals = R[mask]
    return float(vals.min()), float(vals.max())


def _enumerated_range(model: Any, max_states: int) -> tuple[float, float] | None:
    """Exact range over an enumerable model's reachable transitions, or ``None``
    when the model does not enumerate its states (or has more than ``max_states``)
    or has no ``transition_log_prob``."""
    try:
        states = model.enumerate_states()
    except (NotImplementedError, AttributeError, ValueError):
        return None
    num = int(jax.tree_util.tree_leaves(states)[0].shape[0])
    if num > max_states:
        return None
    actions = jnp.arange(int(model.num_actions), dtype=jnp.int32)

    def row(s):
        legal = jnp.asarray(model.legal_actions(s), bool) & ~jnp.asarray(model.is_terminal(s))

        def per_action(a):
            r = jax.vmap(lambda s2: model.reward(s, a, s2))(states)
            reach = jax.vmap(lambda s2: model.transition_log_prob(s2, s, a))(states) > -jnp.inf
            ok = reach & legal[a]
            return jnp.where(ok, r, jnp.inf).min(), jnp.where(ok, r, -jnp.inf).max()

        return jax.vmap(per_action)(actions)

    try:
        lo, hi = jax.jit(lambda: jax.lax.map(row, states))()
    except NotImplementedError:
        return None
    lo, hi = float(jnp.min(lo)), float(jnp.max(hi))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 0.0, 0.0
    return lo, hi


def _sampled_range(model: Any, key: jax.Array, num_rollouts: int,
                   horizon: int) -> tuple[float, float]:
    """Smallest and largest reward over ``num_rollouts`` random walks of ``horizon``
    steps (uniform legal actions; steps after a terminal state are ignored)."""

    def walk(k):
        k0, k_steps = jax.random.split(k)

        def body(carry, kt):
            state, done = carry
            ka, ks = jax.random.split(kt)
            a = legal_uniform_action(ka, jnp.asarray(model.legal_actions(state), bool))
            out = model.step(ks, state, a)
            r = jnp.asarray(out.reward, jnp.float32)
            live = ~done
            nxt = jax.tree_util.tree_map(lambda n, o: jnp.where(live, n, o), out.next_state, state)
            return (nxt, done | out.done), (jnp.where(live, r, jnp.inf), jnp.where(live, r, -jnp.inf))

        s0 = model.init_state(k0)
        carry = (s0, jnp.asarray(model.is_terminal(s0), bool))
        _, (lo, hi) = jax.lax.scan(body, carry, jax.random.split(k_steps, horizon))
        return lo.min(), hi.max()

    lo, hi = jax.jit(jax.vmap(walk))(jax.random.split(key, num_rollouts))
    lo, hi = float(jnp.min(lo)), float(jnp.max(hi))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 0.0, 0.0          # every walk started in a terminal state
    return lo, hi


def reward_range(model: Any, key: jax.Array | None = None, *, num_rollouts: int = 256,
                 horizon: int = 64, max_states: int = MAX_EXACT_STATES,
                 method: str = "auto") -> tuple[float, float]:
    """``(R_min, R_max)``: the smallest and largest one-step reward of ``model``.

    Args:
      model: any pomdpjax model (the protocol of :mod:`pomdpjax.models.base`).
      key: PRNG key for the sampled estimate; needed only when the range is not
        exact (``method="sample"``, or ``"auto"`` on a model that is not finite).
      num_rollouts: random walks of the estimate (> 0).
      horizon: steps per random walk (> 0).
      max_states: largest enumerated state count computed exactly.
      method: ``"auto"`` (exact when possible, see the module docstring, else the
        estimate), ``"exact"`` (raise when it is not possible) or ``"sample"``.

    Returns:
      two Python floats, ``low <= high``; ``(0.0, 0.0)`` when no transition
      leaves a non-terminal state.

    Raises:
      ValueError: an unknown ``method``; ``method="exact"`` on a model without an
        exact range; a non-positive ``num_rollouts`` or ``horizon``; ``key`` missing
        where the estimate is needed.
    """
    if method not in ("auto", "exact", "sample"):
        raise ValueError(f"method must be 'auto', 'exact' or 'sample', got {method!r}")
    for name, v in (("num_rollouts", num_rollouts), ("horizon", horizon)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if method != "sample":
        exact = _tabular_range(model)
        if exact is None:
            exact = _enumerated_range(model, int(max_states))
        if exact is not None:
            return exact
        if method == "exact":
            raise ValueError(f"method='exact': {type(model).__name__} is not tabular and does not "
                             f"enumerate at most max_states={max_states} states with a "
                             f"transition_log_prob; use method='sample' with a key")
    if key is None:
        raise ValueError(f"key: the reward range of {type(model).__name__} is estimated from "
                         f"random walks and needs a jax.random key (jax.random.key(0))")
    check_key(key)
    return _sampled_range(model, key, int(num_rollouts), int(horizon))


def auto_exploration_const(model: Any, key: jax.Array | None = None, *, scale: float = 1.0,
                           fallback: float = 1.0, **range_kwargs: Any) -> float:
    """UCB1's exploration constant on the model's reward scale:
    ``scale * (R_max - R_min)`` from :func:`reward_range`.

    Args:
      model, key: as :func:`reward_range` (``key`` only for the estimate).
      scale: multiplier (> 0, finite).
      fallback: the constant returned when the range is 0 (every reward the same,
        so the rewards give no scale); >= 0, finite.
      **range_kwargs: ``num_rollouts``, ``horizon``, ``max_states``, ``method``.

    Returns:
      a Python float >= 0 (Tiger: 110.0).
    """
    if not (math.isfinite(float(scale)) and float(scale) > 0):
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
    if not (math.isfinite(float(fallback)) and float(fallback) >= 0):
        raise ValueError(f"fallback must be a finite number >= 0, got {fallback!r}")
    low, high = reward_range(model, key, **range_kwargs)
    width = high - low
    return float(scale) * width if width > 0 else float(fallback)
