"""The episode runner and batched evaluation over seeds.

An episode is one ``lax.scan`` over the paper's control loop::

    plan (agent model, belief) -> act -> environment step (T, R, O) -> belief update

It is terminal-aware: once the environment reaches a terminal state nothing changes
any more (state, belief and planner state are frozen, rewards are zero, ``active``
is ``False``). Episode ``i`` of an evaluation uses the key
``jax.random.fold_in(key, i)``, so results do not depend on chunking, batching or
sharding: the same seeds give the same episodes, one by one or ten thousand at once,
from :func:`evaluate` or from the main job (:func:`pomdpjax.batch.run_batch`),
which run on one engine (:mod:`pomdpjax._engine`).

Evaluation departs from the sketch's "``vmap`` of the episode ``scan``": it runs one
``lax.while_loop`` over time around a ``vmap``-ed step (the same step function), so
a batch stops when its last episode terminates, and it carries running sums instead
of per-step arrays. The results are the same, bit for bit; it is faster (see
``docs/performance.md``).

Checks (the same in :func:`run_episode`, :func:`evaluate` and ``run_batch``):

* counts (``num_episodes``, ``max_steps``, ``chunk_size``) are positive integers,
  else a ``ValueError`` naming the argument;
* the agent's model has the environment's number of actions and observation
  structure (``jax.eval_shape``), else a ``ValueError``;
* a planner action of non-integer dtype is a ``TypeError`` when the episode is
  traced; an integer action out of range is clipped into ``[0, num_actions)``
  and counted (``Episode.invalid_actions``, the summary's
  ``invalid_action_steps``);
* full search trees (planner info ``tree_full``), depleted particle beliefs
  (``belief_depleted``) and out-of-range actions are counted in the summary
  (``tree_full_steps``, ``belief_depleted_steps``, ``invalid_action_steps``) and
  raise a ``RuntimeWarning`` from :func:`evaluate`.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import jax
import numpy as np

from pomdpjax._engine import (EvalResult, chunk_plan, compile_chunks, concat_episodes,
                              eval_chunk_size, local_mesh, run_chunk)
from pomdpjax._episode import (Episode, check_count, check_models_match, episode_bytes,
                               episode_keys, make_batch_runner, run_episode)
from pomdpjax._report import run_summary, summarize, warn_flagged
from pomdpjax.models.base import check_key
from pomdpjax.policies import Planner

__all__ = ["Episode", "EvalResult", "run_episode", "evaluate", "episode_keys", "summarize",
           "make_batch_runner", "DEFAULT_MAX_CHUNK", "CHUNK_BYTES", "MIN_EPISODES_PER_DEVICE"]

#: Largest default chunk (episodes per compiled batch) of :func:`evaluate`.
DEFAULT_MAX_CHUNK = 16384
#: Default budget of loop-carry bytes per chunk (states, beliefs, planner states).
CHUNK_BYTES = 256 * 2**20
#: :func:`evaluate` uses no more devices than ``num_episodes // MIN_EPISODES_PER_DEVICE``.
MIN_EPISODES_PER_DEVICE = 256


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
    devices: Sequence[Any] | None = None,
) -> EvalResult:
    """Evaluate ``planner`` over ``num_episodes`` seeds, ``vmap``-batched in chunks.

    Example::

        m = pomdpjax.make("tiger")
        res = pomdpjax.evaluate(jax.random.key(0), m, m, pomdpjax.Histogram.from_model(m),
                                pomdpjax.random_policy(), num_episodes=1000, max_steps=20)
        res.summary["mean_discounted_return"], res.summary["ci95_low"]

    Args:
      key: base key; episode ``i`` uses ``fold_in(key, i)``. Its implementation
        is kept: ``jax.random.key(seed, impl="rbg")`` and the like are an opt-in
        (see ``docs/performance.md``; Threefry, the default, was as fast as any on CPU).
      env_model, agent_model, belief0, planner, max_steps: as in :func:`run_episode`.
      num_episodes: a positive int.
      chunk_size: episodes per compiled batch (a positive int). Default: balanced
        chunks of at most :data:`DEFAULT_MAX_CHUNK` episodes and at most
        :data:`CHUNK_BYTES` of loop carry. The last chunk is padded so that one
        compilation serves all chunks; the chunk is rounded up to a multiple of
        the number of devices.
      progress: optional ``callback(done, total)`` called after each chunk.
      devices: devices to split each chunk over, one compiled program per device
        (the main job's strategy: :func:`pomdpjax._engine.compile_per_device`);
        default one device (splitting pays from about
        :data:`MIN_EPISODES_PER_DEVICE` episodes per device). On a CPU,
        :func:`pomdpjax.runtime.configure_host_devices` gives one device per core.

    Returns:
      :class:`EvalResult` with ``info`` (per-step planner info, ``[N, T]``),
      ``info_sums``, ``terminated``, ``invalid_actions``, ``index`` and
      ``computed`` filled; compile time is measured apart from run time. Results
      do not depend on ``chunk_size`` or ``devices``. ``summary``: see
      :func:`pomdpjax._report.run_summary` (plus ``chunk_size`` and ``devices``).

    Raises:
      ValueError: a count is not a positive integer; the models do not match.
      TypeError: ``key`` is not a PRNG key; the planner's action is not an integer.

    Warns:
      RuntimeWarning: search trees were full, a particle belief was depleted or
        an action was out of range on some step (see the summary's flags).
    """
    n = check_count("num_episodes", num_episodes)
    T = check_count("max_steps", max_steps)
    if chunk_size is not None:
        check_count("chunk_size", chunk_size)
    check_key(key)
    check_models_match(env_model, agent_model)
    # One device unless asked: a device each pays only with enough episodes per
    # device; pomdpjax.batch.run_batch (the command line's path) uses every core.
    devices = list(devices) if devices is not None else jax.local_devices()[:1]
    mesh = local_mesh(devices)
    if chunk_size is None:
        per_episode = max(episode_bytes(env_model, agent_model, belief0, planner), 1)
        cap = max(1, min(DEFAULT_MAX_CHUNK, CHUNK_BYTES // per_episode))
        chunk = eval_chunk_size(n, None, len(devices), cap)
    else:
        chunk = eval_chunk_size(n, chunk_size, len(devices))
    compiled, sharding, compile_s = compile_chunks(key, env_model, agent_model, belief0, planner,
                                                   T, mesh, chunk, cached=False)
    parts = []
    t0 = time.perf_counter()
    for _, start, count in chunk_plan(n, chunk):
        parts.append(run_chunk(compiled, sharding, key, start, chunk, count))
        if progress is not None:
            progress(start + count, n)
    run_s = time.perf_counter() - t0
    ep = concat_episodes(parts)
    info = dict(ep.info)
    info_sums = {k: np.asarray(v).sum(axis=1) for k, v in info.items()}
    sims = float(np.asarray(info_sums["num_sims"], np.float64).sum()) if "num_sims" in info else 0.0
    summary = run_summary(ep.discounted_return, ep.undiscounted_return, ep.steps, info_sums,
                          ep.invalid_actions, compile_s=compile_s, run_s=run_s,
                          steps_done=float(np.sum(ep.steps)), sims_done=sims,
                          chunk_size=chunk, devices=len(devices))
    warn_flagged(summary)
    return EvalResult(ep.discounted_return, ep.undiscounted_return, ep.steps, info, summary,
                      terminated=ep.terminated, invalid_actions=ep.invalid_actions,
                      info_sums=info_sums, index=np.arange(n, dtype=np.int64),
                      computed=np.ones(n, bool))
