"""Exact value iteration over alpha vectors (conditional plans).

``V_h(b) = max_{alpha in Gamma_h} alpha . b`` where ``Gamma_0 = {0}`` and one exact
backup builds, for every action ``a`` and every map ``sigma`` from observations to
``Gamma_{h-1}``, the vector of the plan "do ``a``, then on seeing ``o`` follow
``sigma(o)``"::

    alpha_{a,sigma}(s) = R(a, s) + g sum_o sum_s' T(s'|s,a) O(o|s',a) sigma(o)(s')

- :func:`exact_value_iteration` enumerates all ``A |Gamma_{h-1}|^O`` of them (the
  paper's conditional-plan enumeration, no pruning): only for short horizons.
- :func:`pruned_value_iteration` is incremental pruning (Cassandra, Littman & Zhang
  1997): the cross-sum over observations is pruned after each observation by
  pointwise dominance and then a linear-programming filter (Lark's algorithm through
  ``scipy.optimize.linprog``). It runs to convergence on small problems (Tiger) and
  returns rigorous bounds: with ``d = sup_b |V_h(b) - V_{h-1}(b)|`` (computed
  exactly by linear programs) and ``eta = 2 O eps`` the most that pruning with
  tolerance ``eps`` can lose in one backup, ``|V_h - V*| <= (g d + eta) / (1 - g)``
  everywhere.

The projections ``g_{a,o}`` are computed for all vectors at once through the shared
``expect_next`` interface (dense or sparse models); Python loops run only over
horizon steps, actions and observations, never over states or vectors in a backup.
Terminal states have value zero (the runner stops there).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.alpha import (AlphaVectorPolicy, OfflineResult, SolveClock,
                                    check_time_limit, linear_model, masked_reward, terminal_mask)

__all__ = ["exact_value_iteration", "pruned_value_iteration", "projections", "prune",
           "sup_norm_difference"]


@jax.jit
def _projections(model, alphas):
    O = jnp.asarray(model.O, jnp.float32)                          # [A, S', O]
    vals = jnp.einsum("aso,ns->aons", O.astype(alphas.dtype), alphas)                   # [A, O, N, S']
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    fut = jax.vmap(lambda v, a: model.expect_next(v, a))(vals, acts)  # [A, O, N, S]
    g = model.discount * fut.astype(alphas.dtype)
    return jnp.where(terminal_mask(model)[None, None, None], 0.0, g)


def projections(model: Any, alphas: Any) -> np.ndarray:
    """float64[A, O, N, S]: ``g[a,o,i,s] = g sum_s' T(s'|s,a) O(o|s',a) alphas[i,s']``.

    Args:
      model: linear-algebra model (see :func:`~pomdpjax.solvers.alpha.linear_model`).
      alphas: float[N, S].
    """
    alphas = np.asarray(alphas, np.float64)
    n = alphas.shape[0]
    cap = 1 << max(3, (n - 1).bit_length())   # pad to a power of two: few recompilations
    padded = np.zeros((cap, alphas.shape[1]), np.float64)
    padded[:n] = alphas
    # Exact pruning compares vectors to ~1e-9: float32 round-off would leave
    # near-duplicate vectors that no LP can remove, so the backup runs in float64.
    with jax.enable_x64(True):
        g = _projections(model, jnp.asarray(padded, jnp.float64))
        return np.asarray(g, np.float64)[:, :, :n]


def _cross_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[Na*Nb, S]: every ``a[i] + b[j]``."""
    return (a[:, None, :] + b[None, :, :]).reshape(-1, a.shape[1])


def _check_horizon(horizon: Any) -> int:
    try:
        h = int(horizon)
    except (TypeError, ValueError):
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if h != horizon or h <= 0:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    return h


def exact_value_iteration(model: Any, horizon: int, max_vectors: int = 200_000) -> OfflineResult:
    """Finite-horizon exact value iteration by enumerating conditional plans.

    Args:
      model: a tabular model.
      horizon: number of steps h >= 1 (``V_h`` with ``V_0 = 0``).
      max_vectors: refuse (``ValueError``) when a step would create more vectors;
        the count is ``A * N^O``, which explodes after a few steps.

    Returns:
      :class:`OfflineResult` whose policy holds every vector of ``Gamma_h`` (with
      duplicates removed) and ``value = V_h(b0)``; no bounds (finite horizon).
    """
    h = _check_horizon(horizon)
    with SolveClock() as clock:
        return _enumerate(model, h, max_vectors, clock)


def _enumerate(model: Any, h: int, max_vectors: int, clock: SolveClock) -> OfflineResult:
    """:func:`exact_value_iteration`'s steps, timed by ``clock``."""
    model = linear_model(model)
    A, S, nO = model.num_actions, model.num_states, model.num_obs
    R = np.asarray(masked_reward(model), np.float64)
    alphas = np.zeros((1, S))
    actions = np.zeros((1,), np.int32)
    hist = []
    for step in range(h):
        n = alphas.shape[0]
        count = A * n ** nO
        if count > max_vectors:
            raise ValueError(f"horizon {h}: step {step + 1} would enumerate {count} vectors "
                             f"(A={A} * N={n}^O={nO}), more than max_vectors={max_vectors}; "
                             f"use pruned_value_iteration")
        g = projections(model, alphas)                              # [A, O, N, S]
        new, acts = [], []
        for a in range(A):
            acc = g[a, 0]
            for o in range(1, nO):
                acc = _cross_sum(acc, g[a, o])
            new.append(acc + R[a][None])
            acts.append(np.full(acc.shape[0], a, np.int32))
        alphas, actions = _unique(np.concatenate(new), np.concatenate(acts))
        v = float(np.max(alphas @ np.asarray(model.b0, np.float64)))
        hist.append((clock.wall(), float("nan"), float("nan")))
    policy = AlphaVectorPolicy.create(alphas, actions)
    return OfflineResult(policy=policy, lower=None, upper=None, value=v,
                         wall_s=clock.wall(), iterations=h, history=tuple(hist),
                         info={"solver": "vi-enumerate", "horizon": h,
                               "compile_s": clock.compile_s()})


def _unique(alphas: np.ndarray, actions: np.ndarray, decimals: int = 9):
    _, idx = np.unique(np.round(alphas, decimals), axis=0, return_index=True)
    idx = np.sort(idx)
    return alphas[idx], actions[idx]


# ----- pruning ---------------------------------------------------------------------
def _pointwise_filter(alphas: np.ndarray, eps: float) -> np.ndarray:
    """Indices of vectors not weakly dominated by another (exact duplicates: keep the first)."""
    n = alphas.shape[0]
    if n <= 1:
        return np.arange(n)
    # dom[i, j]: j >= i everywhere (within eps)
    keep = np.ones(n, bool)
    chunk = max(1, int(2e7 // max(1, n * alphas.shape[1])))
    for start in range(0, n, chunk):  # chunks bound the [c, n, S] temporary, not a per-vector loop
        blk = alphas[start:start + chunk]
        ge = np.all(alphas[None, :, :] >= blk[:, None, :] - eps, axis=2)      # [c, n]
        gt = np.any(alphas[None, :, :] > blk[:, None, :] + eps, axis=2)       # [c, n]
        idx = np.arange(start, start + blk.shape[0])
        same = ge & ~gt                                                      # equal within eps
        earlier = np.arange(n)[None, :] < idx[:, None]
        dominated = np.any(ge & gt, axis=1) | np.any(same & earlier, axis=1)
        keep[idx] = ~dominated
    return np.flatnonzero(keep)


def _witness_lp(v: np.ndarray, others: np.ndarray) -> tuple[float, np.ndarray]:
    """max d s.t. (v - w) . b >= d for all w in others, b in the simplex; returns (d, b)."""
    S = v.shape[0]
    # variables x = [b (S), d]; minimise -d
    c = np.zeros(S + 1)
    c[-1] = -1.0
    A_ub = np.hstack([others - v[None, :], np.ones((others.shape[0], 1))])   # (w - v).b + d <= 0
    b_ub = np.zeros(others.shape[0])
    A_eq = np.hstack([np.ones((1, S)), np.zeros((1, 1))])
    bounds = [(0, None)] * S + [(None, None)]
    # imported here: at module level scipy.optimize would slow every `import pomdpjax`
    from scipy.optimize import linprog

    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=[1.0], bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"linear program for the pruning filter failed: {res.message}")
    return float(-res.fun), res.x[:S]


def prune(alphas: np.ndarray, actions: np.ndarray | None = None, eps: float = 1e-9,
          num_samples: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """The parsimonious subset of ``alphas`` (every kept vector is best somewhere).

    Pointwise dominance first; then Lark's filter: vectors that win at a simplex
    corner or at one of ``num_samples`` random beliefs are kept outright, and each
    remaining candidate gets one LP asking for a belief where it beats every kept
    vector by more than ``eps``; the candidate best at that witness is kept.

    Args:
      alphas: float[N, S]; actions: optional int[N] carried along.

    Returns:
      ``(alphas[keep], actions[keep])``.
    """
    alphas = np.asarray(alphas, np.float64)
    n, S = alphas.shape
    idx = _pointwise_filter(alphas, eps)
    if idx.size <= 1:
        return alphas[idx], (None if actions is None else actions[idx])
    cand = alphas[idx]
    rng = np.random.default_rng(seed)
    probes = np.concatenate([np.eye(S), rng.dirichlet(np.ones(S), size=num_samples)])
    winners = np.unique(np.argmax(probes @ cand.T, axis=1))
    kept = list(winners)
    kept_set = set(kept)
    remaining = [i for i in range(cand.shape[0]) if i not in kept_set]
    while remaining:
        i = remaining.pop()
        d, b = _witness_lp(cand[i], cand[kept])
        if d > eps:
            pool = remaining + [i]
            j = pool[int(np.argmax(cand[pool] @ b))]
            kept.append(j)
            if j != i:
                remaining.remove(j)
                remaining.append(i)
    kept = np.sort(np.asarray(kept))
    sel = idx[kept]
    return alphas[sel], (None if actions is None else actions[sel])


def _sup_one_sided(a: np.ndarray, b: np.ndarray) -> float:
    """``sup_beliefs max_i a_i.x - max_j b_j.x`` (one LP per vector of ``a``)."""
    best = -np.inf
    for v in a:  # one LP per vector; the sets are pruned (small)
        d, _ = _witness_lp(v, b)
        best = max(best, d)
    return best


def sup_norm_difference(a: np.ndarray, b: np.ndarray) -> float:
    """``sup over beliefs |V_a - V_b|`` for two alpha sets, exactly (LPs)."""
    return max(_sup_one_sided(a, b), _sup_one_sided(b, a), 0.0)


def pruned_value_iteration(model: Any, horizon: int | None = None, tol: float = 1e-3,
                           time_limit: float | None = None, max_iter: int = 10_000,
                           eps: float = 1e-9, init: AlphaVectorPolicy | None = None) -> OfflineResult:
    """Exact value iteration with incremental pruning.

    Args:
      model: a tabular model (small: every LP has ``S + 1`` variables).
      horizon: run exactly this many backups (finite-horizon ``V_h``); when ``None``
        iterate until the bound width ``2 g eps_h / (1 - g)`` is at most ``tol``.
      tol: target width of ``[lower, upper]`` at every belief (infinite horizon).
      time_limit: stop after this many seconds of solving, compilation excluded
        (as PBVI's; ``info["compile_s"]`` reports it), checked after each
        backup: a run overshoots by at most one backup.
      max_iter: cap on backups.
      eps: pruning tolerance.
      init: start from these vectors instead of ``V_0 = 0`` (a warm start, e.g. a
        point-based solution). The bounds stay rigorous for any start: they only use
        the contraction of the exact backup.

    Returns:
      :class:`OfflineResult`; for the infinite horizon (``discount < 1``) ``lower``
      and ``upper`` bound ``V*(b0)``: ``V_h(b0) -/+ g eps_h / (1 - g)``.
    """
    if horizon is not None:
        horizon = _check_horizon(horizon)
    time_limit = check_time_limit(time_limit)
    if not float(tol) > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    with SolveClock() as clock:
        return _pruned(model, horizon, tol, time_limit, max_iter, eps, init, clock)


def _pruned(model: Any, horizon: int | None, tol: float, time_limit: float | None,
            max_iter: int, eps: float, init: AlphaVectorPolicy | None,
            clock: SolveClock) -> OfflineResult:
    """:func:`pruned_value_iteration`'s loop, timed by ``clock``."""
    model = linear_model(model)
    A, S, nO = model.num_actions, model.num_states, model.num_obs
    gamma = float(model.discount)
    R = np.asarray(masked_reward(model), np.float64)
    b0 = np.asarray(model.b0, np.float64)
    if init is None:
        alphas = np.zeros((1, S))
        actions = np.zeros((1,), np.int32)
    else:
        if init.num_states != S:
            raise ValueError(f"init has vectors over {init.num_states} states, the model has S={S}")
        alphas, actions = prune(np.asarray(init.alphas, np.float64), np.asarray(init.actions), eps=eps)
    hist = []
    lower = upper = None
    width = np.inf
    k = 0
    n_steps = horizon if horizon is not None else max_iter
    while k < n_steps:
        g = projections(model, alphas)                              # [A, O, N, S]
        new, acts = [], []
        for a in range(A):
            acc, _ = prune(g[a, 0], eps=eps)
            for o in range(1, nO):
                nxt, _ = prune(g[a, o], eps=eps)
                acc, _ = prune(_cross_sum(acc, nxt), eps=eps)
            new.append(acc + R[a][None])
            acts.append(np.full(acc.shape[0], a, np.int32))
        new_alphas, new_actions = prune(np.concatenate(new), np.concatenate(acts), eps=eps)
        k += 1
        v = float(np.max(new_alphas @ b0))
        if horizon is None and gamma < 1.0:
            diff = sup_norm_difference(new_alphas, alphas)
            # each prune loses at most eps at any belief; a backup prunes 2 * O times
            # along any chain of the incremental cross-sum
            eta = 2 * nO * eps
            width = (gamma * diff + eta) / (1.0 - gamma)
            lower, upper = v - width, v + width
        alphas, actions = new_alphas, new_actions
        hist.append((clock.wall(), np.nan if lower is None else lower,
                     np.nan if upper is None else upper))
        if horizon is None and 2 * width <= tol:
            break
        if time_limit is not None and clock.elapsed() >= time_limit:
            break
    policy = AlphaVectorPolicy.create(alphas, actions)
    return OfflineResult(policy=policy, lower=lower, upper=upper, value=float(np.max(alphas @ b0)),
                         wall_s=clock.wall(), iterations=k, history=tuple(hist),
                         info={"solver": "vi", "converged": bool(2 * width <= tol),
                               "bound_width": float(2 * width) if np.isfinite(width) else None,
                               "compile_s": clock.compile_s()})
