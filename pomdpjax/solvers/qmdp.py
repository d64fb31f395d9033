"""QMDP and the fast informed bound (Hauskrecht 2000): upper bounds on ``V*``.

Both are value iterations on ``A`` vectors ``Q[a] in R^S``; the bound at a belief is
``max_a Q[a] . b`` and the greedy policy is the :class:`AlphaVectorPolicy` with
those ``A`` vectors.

- QMDP (the underlying MDP's Q-function, observations ignored after one step)::

      Q[a, s] = R(a, s) + g sum_s' T(s'|s, a) max_a' Q[a', s']

- Fast informed bound (FIB: the observation is seen, the state is not)::

      Q[a, s] = R(a, s) + g sum_o max_a' sum_s' T(s'|s, a) O(o|s', a) Q[a', s']

Why the iterates are bounds at every step, not only at convergence: QMDP starts
from the constant ``max(R) / (1 - g)`` (``max(R, 0)`` when there are terminal
states), for which one backup can only lower the value, so the iteration decreases
monotonically towards its fixed point and each iterate is an upper bound on ``V*``.
FIB starts from the QMDP iterate: the FIB backup of any ``Q`` is at most its QMDP
backup, so the FIB iterates also decrease monotonically, stay above ``V*``, and are
at most the QMDP vectors elementwise (``FIB <= QMDP``).

Only the shared linear-algebra interface is used (``expected_reward``,
``expect_next``, ``O``), so dense and sparse tabular models both work.
"""
from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import device_array
from pomdpjax.solvers.alpha import (AlphaVectorPolicy, OfflineResult, SolveClock,
                                    check_discount, check_time_limit, linear_model,
                                    masked_reward, terminal_mask)

__all__ = ["qmdp", "fast_informed_bound", "qmdp_backup", "fib_backup", "fib_backup_grouped",
           "fib_observation_groups", "upper_start"]


def upper_start(model: Any) -> jax.Array:
    """float32[A, S]: the constant upper bound ``max(R) / (1 - g)`` (see module doc)."""
    r = masked_reward(model)
    rmax = jnp.max(r)
    rmax = jnp.where(jnp.any(terminal_mask(model)), jnp.maximum(rmax, 0.0), rmax)
    return jnp.full(r.shape, rmax / (1.0 - model.discount), jnp.float32)


def _expect_all(model: Any, values: jax.Array) -> jax.Array:
    """float32[A, ..., S]: ``expect_next(values[a], a)`` for every action a."""
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    return jax.vmap(lambda v, a: model.expect_next(v, a))(values, acts)


def qmdp_backup(model: Any, q: jax.Array) -> jax.Array:
    """One QMDP backup of ``q`` float32[A, S] -> float32[A, S]."""
    v = jnp.max(q, axis=0)                                            # [S']
    fut = _expect_all(model, jnp.broadcast_to(v, q.shape))            # [A, S]
    out = masked_reward(model) + model.discount * fut
    return jnp.where(terminal_mask(model)[None], 0.0, out)


def fib_backup(model: Any, q: jax.Array) -> jax.Array:
    """One fast-informed-bound backup of ``q`` float32[A, S] -> float32[A, S]."""
    O = jnp.asarray(model.O, jnp.float32)                             # [A, S', O]
    # vals[a, o, a', s'] = O(o | s', a) q[a', s']
    vals = jnp.einsum("aso,bs->aobs", O, q)
    fut = _expect_all(model, vals)                                    # [A, O, A', S]
    out = masked_reward(model) + model.discount * jnp.max(fut, axis=2).sum(axis=1)
    return jnp.where(terminal_mask(model)[None], 0.0, out)


def fib_observation_groups(model: Any) -> tuple[jax.Array, ...] | None:
    """The successor-and-observation pairs of a sparse model whose states emit few
    observations, for :func:`fib_backup_grouped`; ``None`` (the dense backup) where
    grouping would not be cheaper.

    For each ``(a, s)`` the entries are the ``J k`` pairs of a successor
    ``next_states[a, s, j]`` and one of the ``k`` observations of non-zero
    probability it can emit (``k`` the most any state emits): ``(succ int32[A, S,
    J k], weight float32[A, S, J k] = T(s'|s, a) O(o|s', a), same float32[A, S,
    J k, J k]`` (1 where two entries have the same observation), ``lead
    float32[A, S, J k]`` (1 at the first entry of each observation)). Used where
    ``J k^2 < O`` (host side, on a concrete model): the grouped backup costs
    ``O(A S (J k)^2 A)`` against ``O(A S O J A)``. On TagAvoid (``J = 5``,
    ``k = 1`` of 30 observations) a grouped backup is an order of magnitude cheaper
    than the dense one.
    """
    if not hasattr(model, "next_states"):
        return None
    O = np.asarray(model.O, np.float32)                               # [A, S', O]
    k = int(np.max(np.sum(O > 0, axis=-1)))
    ns = np.asarray(model.next_states)
    A, S, J = ns.shape
    if J * k * k >= O.shape[-1]:
        return None
    oi = np.argsort(-O, axis=-1, kind="stable")[..., :k]              # [A, S', k]
    ov = np.take_along_axis(O, oi, axis=-1)
    a_ix = np.arange(A)[:, None, None]
    obs = oi[a_ix, ns].reshape(A, S, J * k)                           # [A, S, J k]
    w = (np.asarray(model.next_probs, np.float32)[..., None] * ov[a_ix, ns]).reshape(A, S, J * k)
    # entries of weight zero (padding successors, unused observation slots) add
    # nothing to whichever group they join
    same = (obs[..., :, None] == obs[..., None, :]).astype(np.float32)
    lead = np.ones(obs.shape, np.float32)
    for i in range(1, J * k):
        lead[..., i] = np.all(obs[..., :i] != obs[..., i:i + 1], axis=-1)
    succ = np.repeat(ns, k, axis=-1)
    return (device_array(succ, np.int32), device_array(w, np.float32),
            device_array(same, np.float32), device_array(lead, np.float32))


def fib_backup_grouped(model: Any, q: jax.Array, groups: tuple[jax.Array, ...]) -> jax.Array:
    """:func:`fib_backup` through :func:`fib_observation_groups`: for each ``(a,
    s)``, ``sum_o max_a' sum_{s'} T O Q[a', s']`` summed over its successor and
    observation pairs, grouped by observation, instead of over every observation
    and successor (the same value, up to the order of the sums)."""
    succ, w, same, lead = groups
    c = w[..., None] * q.T[succ]                                      # [A, S, E, A']
    # a broadcast product and sum, not a batched dot: XLA:CPU runs A S tiny
    # matrix products one by one (TagAvoid: 4,350 of 5 x 5 a backup)
    per_obs = jnp.sum(same[..., None] * c[..., None, :, :], axis=-2)  # [A, S, E, A']
    fut = jnp.sum(lead * jnp.max(per_obs, axis=-1), axis=-1)          # [A, S]
    out = masked_reward(model) + model.discount * fut
    return jnp.where(terminal_mask(model)[None], 0.0, out)


@partial(jax.jit, static_argnames=("kind", "max_iter"))
def _iterate(model, q0, tol, kind: str, max_iter: int, groups=None):
    """``(Q, last change, iterations)`` from ``q0`` (``None``: :func:`upper_start`,
    computed here rather than as eager operations, each its own small program)."""
    q0 = upper_start(model) if q0 is None else q0
    if kind == "qmdp":
        backup = qmdp_backup
    elif groups is None:
        backup = fib_backup
    else:
        backup = partial(fib_backup_grouped, groups=groups)

    def cond(c):
        _, delta, k = c
        return (delta > tol) & (k < max_iter)

    def body(c):
        q, _, k = c
        q2 = backup(model, q)
        return q2, jnp.max(jnp.abs(q2 - q)), k + 1

    q, delta, k = jax.lax.while_loop(cond, body, (q0, jnp.asarray(jnp.inf, jnp.float32),
                                                  jnp.asarray(0, jnp.int32)))
    return q, delta, k


def _solve(model: Any, kind: str, tol: float, max_iter: int, q0=None) -> tuple[jax.Array, int, float]:
    if not (float(tol) > 0):
        raise ValueError(f"tol must be positive, got {tol}")
    if int(max_iter) <= 0:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter}")
    groups = fib_observation_groups(model) if kind == "fib" else None
    q, delta, k = _iterate(model, q0, np.float32(tol), kind, int(max_iter), groups)
    if not np.all(np.isfinite(np.asarray(q))):
        raise FloatingPointError(f"{kind} produced non-finite values (check the model's rewards)")
    return q, int(k), float(delta)


def _result(model, q, iters, delta, clock: SolveClock, name) -> OfflineResult:
    policy = AlphaVectorPolicy(q, device_array(np.arange(model.num_actions), np.int32))
    # on the host: eager operations would each compile a small program
    v0 = float(np.max(np.asarray(q, np.float64) @ np.asarray(model.b0, np.float64)))
    return OfflineResult(policy=policy, lower=None, upper=v0, value=v0,
                         wall_s=clock.wall(), iterations=iters,
                         history=((clock.wall(), float("nan"), v0),),
                         info={"solver": name, "residual": delta,
                               "compile_s": clock.compile_s()})


def qmdp(model: Any, tol: float = 1e-4, max_iter: int = 100_000,
         time_limit: float | None = None) -> OfflineResult:
    """QMDP: an upper bound on ``V*`` and its greedy policy.

    Args:
      model: a tabular model (dense or sparse; anything with ``as_tabular``).
      tol: stop when the sup-norm change of ``Q`` is at most ``tol``.
      max_iter: cap on backups.
      time_limit: accepted for a uniform interface (QMDP is one compiled loop);
        must be positive when given.

    Returns:
      :class:`OfflineResult` with ``upper = max_a Q[a] . b0`` and the ``A``
      Q-vectors as the policy.
    """
    check_time_limit(time_limit)
    with SolveClock() as clock:
        model = linear_model(model)
        check_discount(model, "qmdp")
        q, k, delta = _solve(model, "qmdp", tol, max_iter)
        return _result(model, q, k, delta, clock, "qmdp")


def fast_informed_bound(model: Any, tol: float = 1e-4, max_iter: int = 100_000,
                        time_limit: float | None = None) -> OfflineResult:
    """The fast informed bound: an upper bound at most QMDP's, and its policy.

    Same arguments as :func:`qmdp`; starts from the QMDP vectors (so the result is
    elementwise at most QMDP's, see the module docstring).
    """
    check_time_limit(time_limit)
    with SolveClock() as clock:
        model = linear_model(model)
        check_discount(model, "fib")
        q_mdp, k1, _ = _solve(model, "qmdp", tol, max_iter)
        q, k2, delta = _solve(model, "fib", tol, max_iter, q0=q_mdp)
        return _result(model, q, k1 + k2, delta, clock, "fib")
