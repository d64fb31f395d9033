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

import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.alpha import (AlphaVectorPolicy, OfflineResult, check_discount,
                                    check_time_limit, linear_model, masked_reward,
                                    terminal_mask)

__all__ = ["qmdp", "fast_informed_bound", "qmdp_backup", "fib_backup", "upper_start"]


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


@partial(jax.jit, static_argnames=("kind", "max_iter"))
def _iterate(model, q0, tol, kind: str, max_iter: int):
    backup = qmdp_backup if kind == "qmdp" else fib_backup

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
    q0 = upper_start(model) if q0 is None else q0
    q, delta, k = _iterate(model, q0, jnp.float32(tol), kind, int(max_iter))
    q = np.asarray(q)
    if not np.all(np.isfinite(q)):
        raise FloatingPointError(f"{kind} produced non-finite values (check the model's rewards)")
    return jnp.asarray(q), int(k), float(delta)


def _result(model, q, iters, delta, t0, name) -> OfflineResult:
    policy = AlphaVectorPolicy(q, jnp.arange(model.num_actions, dtype=jnp.int32))
    v0 = float(policy.value(model.b0))
    return OfflineResult(policy=policy, lower=None, upper=v0, value=v0,
                         wall_s=time.perf_counter() - t0, iterations=iters,
                         history=((time.perf_counter() - t0, float("nan"), v0),),
                         info={"solver": name, "residual": delta})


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
    t0 = time.perf_counter()
    model = linear_model(model)
    check_discount(model, "qmdp")
    q, k, delta = _solve(model, "qmdp", tol, max_iter)
    return _result(model, q, k, delta, t0, "qmdp")


def fast_informed_bound(model: Any, tol: float = 1e-4, max_iter: int = 100_000,
                        time_limit: float | None = None) -> OfflineResult:
    """The fast informed bound: an upper bound at most QMDP's, and its policy.

    Same arguments as :func:`qmdp`; starts from the QMDP vectors (so the result is
    elementwise at most QMDP's, see the module docstring).
    """
    check_time_limit(time_limit)
    t0 = time.perf_counter()
    model = linear_model(model)
    check_discount(model, "fib")
    q_mdp, k1, _ = _solve(model, "qmdp", tol, max_iter)
    q, k2, delta = _solve(model, "fib", tol, max_iter, q0=q_mdp)
    return _result(model, q, k1 + k2, delta, t0, "fib")


# ----- registry: ``eval --solver qmdp|fib`` ---------------------------------------
def _qmdp_factory(model, settings):
    return qmdp(model, time_limit=settings.get("time_limit")).policy.as_planner("qmdp")


def _fib_factory(model, settings):
    return fast_informed_bound(model, time_limit=settings.get("time_limit")).policy.as_planner("fib")


def _register() -> None:
    from pomdpjax.solvers.registry import register_solver

    register_solver("qmdp", _qmdp_factory)
    register_solver("fib", _fib_factory)


_register()
