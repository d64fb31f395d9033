"""The episode runner and batched evaluation over seeds.

An episode is one ``lax.scan`` over the paper's control loop::

    plan (agent model, belief) -> act -> environment step (T, R, O) -> belief update

It is terminal-aware: once the environment reaches a terminal state nothing changes
any more (state, belief and planner state are frozen, rewards are zero, ``active``
is ``False``). Episode ``i`` of an evaluation uses the key
``jax.random.fold_in(key, i)``, so results do not depend on chunking, batching or
sharding: the same seeds give the same episodes, one by one or ten thousand at once.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.base import check_key
from pomdpjax.policies import Planner

__all__ = ["Episode", "EvalResult", "run_episode", "evaluate", "episode_keys", "summarize"]


class Episode(NamedTuple):
    """One rolled-out episode (leading axis ``T = max_steps`` on per-step fields).

    Attributes:
      actions: int32[T]; rewards: float32[T] (zero after termination);
      observations: pytree with leading axis T; active: bool[T], the step was
      taken (the episode had not yet terminated); info: dict of float32[T] scalar
      diagnostics from the planner;
      discounted_return: float32, ``Σ_t γ^t r_t`` with the environment's γ;
      undiscounted_return: float32; steps: int32, steps taken;
      terminated: bool, a terminal state was reached.
    """

    actions: jax.Array
    rewards: jax.Array
    observations: Any
    active: jax.Array
    info: dict
    discounted_return: jax.Array
    undiscounted_return: jax.Array
    steps: jax.Array
    terminated: jax.Array


def _scalar_info(info: Any) -> dict:
    if not isinstance(info, dict):
        return {}
    return {k: jnp.asarray(v, jnp.float32) for k, v in info.items()
            if hasattr(v, "shape") and jnp.ndim(v) == 0}


def _resolve_belief(belief0: Any, key: jax.Array) -> Any:
    return belief0(key) if callable(belief0) else belief0


def run_episode(
    key: jax.Array,
    env_model: Any,
    agent_model: Any,
    belief0: Any,
    planner: Planner,
    max_steps: int,
) -> Episode:
    """Roll out one episode of at most ``max_steps`` steps.

    Args:
      key: PRNG key; the same key gives the same episode.
      env_model: the environment's model (true dynamics; may be a blackbox).
      agent_model: the model the agent plans and filters with.
      belief0: the agent's initial belief, or a function ``key -> belief``.
      planner: a :class:`pomdpjax.policies.Planner`.
      max_steps: static episode length cap (> 0).

    Returns:
      An :class:`Episode`.
    """
    if int(max_steps) <= 0:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    k_state, k_belief, k_pinit, k_loop = jax.random.split(key, 4)
    state = env_model.init_state(k_state)
    belief = _resolve_belief(belief0, k_belief)
    pstate = planner.init(k_pinit, agent_model, belief)
    done0 = jnp.asarray(env_model.is_terminal(state), bool)
    gamma = float(env_model.discount)

    def active_step(args):
        k, st, b, ps = args
        k_plan, k_env, k_upd = jax.random.split(k, 3)
        action, ps2, info = planner.plan(k_plan, agent_model, b, ps)
        action = jnp.asarray(action, jnp.int32)
        out = env_model.step(k_env, st, action)
        b2, ps3 = planner.update(k_upd, agent_model, b, ps2, action, out.observation)
        return (out.next_state, b2, ps3, jnp.asarray(out.done, bool), action,
                jnp.asarray(out.reward, jnp.float32), out.observation, _scalar_info(info))

    def body(carry, k):
        st, b, ps, done, g = carry
        args = (k, st, b, ps)
        shapes = jax.eval_shape(active_step, args)

        def idle(args):
            _, st, b, ps = args
            z = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[4:])
            return (st, b, ps, jnp.asarray(True)) + z

        st2, b2, ps2, d2, a, r, o, info = jax.lax.cond(done, idle, active_step, args)
        out = (a, r, o, ~done, info, g * r)
        return (st2, b2, ps2, d2 | done, g * gamma), out

    carry0 = (state, belief, pstate, done0, jnp.asarray(1.0, jnp.float32))
    (_, _, _, done, _), (acts, rews, obs, active, info, drews) = jax.lax.scan(
        body, carry0, jax.random.split(k_loop, int(max_steps)))
    return Episode(acts, rews, obs, active, info, drews.sum(), rews.sum(),
                   active.sum().astype(jnp.int32), done)


def episode_keys(key: jax.Array, start: int, count: int) -> jax.Array:
    """Keys of episodes ``start .. start+count-1``: ``fold_in(key, i)``."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, start + count, dtype=jnp.uint32))


class EvalResult(NamedTuple):
    """Per-episode results (numpy, length N) and a summary dict.

    ``summary`` holds ``episodes``, ``mean_discounted_return``, ``stderr``,
    ``ci95_low``, ``ci95_high``, ``mean_return``, ``mean_steps``, ``total_steps``,
    ``compile_s``, ``run_s`` and ``env_steps_per_s`` (steps taken / run time).
    """

    discounted_returns: np.ndarray
    returns: np.ndarray
    steps: np.ndarray
    info: dict
    summary: dict


def summarize(discounted: np.ndarray, returns: np.ndarray, steps: np.ndarray) -> dict:
    """Mean, standard error (ddof=1) and a normal-approximation 95% interval."""
    n = int(discounted.shape[0])
    mean = float(np.mean(discounted))
    se = float(np.std(discounted, ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {
        "episodes": n,
        "mean_discounted_return": mean,
        "stderr": se,
        "ci95_low": mean - 1.96 * se,
        "ci95_high": mean + 1.96 * se,
        "mean_return": float(np.mean(returns)),
        "mean_steps": float(np.mean(steps)),
        "total_steps": int(np.sum(steps)),
    }


def make_batch_runner(env_model, agent_model, belief0, planner, max_steps) -> Callable:
    """A jitted ``keys[B] -> Episode`` (batched) for the given problem."""

    def one(k):
        ep = run_episode(k, env_model, agent_model, belief0, planner, max_steps)
        # Drop per-step observations: they can be large and evaluation does not need them.
        return ep._replace(observations=())

    return jax.jit(jax.vmap(one))


def evaluate(
    key: jax.Array,
    env_model: Any,
    agent_model: Any,
    belief0: Any,
    planner: Planner,
    num_episodes: int,
    max_steps: int,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Evaluate ``planner`` over ``num_episodes`` seeds, ``vmap``-batched in chunks.

    Args:
      key: base key; episode ``i`` uses ``fold_in(key, i)``.
      env_model, agent_model, belief0, planner, max_steps: as in :func:`run_episode`.
      num_episodes: > 0.
      chunk_size: episodes per compiled batch (default ``min(num_episodes, 8192)``);
        the last chunk is padded so that one compilation serves all chunks.
      progress: optional ``callback(done, total)`` called after each chunk.

    Returns:
      :class:`EvalResult`; compile time is measured apart from run time.
    """
    if int(num_episodes) <= 0:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes}")
    if int(max_steps) <= 0:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    check_key(key)
    n = int(num_episodes)
    chunk = int(chunk_size) if chunk_size else min(n, 8192)
    if chunk <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    runner = make_batch_runner(env_model, agent_model, belief0, planner, max_steps)
    t0 = time.perf_counter()
    compiled = runner.lower(episode_keys(key, 0, chunk)).compile()
    compile_s = time.perf_counter() - t0

    parts = []
    t0 = time.perf_counter()
    for start in range(0, n, chunk):
        count = min(chunk, n - start)
        ep = compiled(episode_keys(key, start, chunk))
        ep = jax.tree_util.tree_map(lambda x: np.asarray(x)[:count], ep)
        parts.append(ep)
        if progress is not None:
            progress(start + count, n)
    run_s = time.perf_counter() - t0
    cat = lambda *xs: np.concatenate(xs, axis=0)
    ep = jax.tree_util.tree_map(cat, *parts) if len(parts) > 1 else parts[0]
    summary = summarize(ep.discounted_return, ep.undiscounted_return, ep.steps)
    summary.update(compile_s=compile_s, run_s=run_s,
                   env_steps_per_s=summary["total_steps"] / max(run_s, 1e-12))
    info = {k: v for k, v in ep.info.items()}
    return EvalResult(ep.discounted_return, ep.undiscounted_return, ep.steps, info, summary)
