"""Episodes planned by wall-clock time: the control loop of a robot, host side.

A planner that plans for ``S`` seconds a step (a
:class:`~pomdpjax.solvers.timed.TimedPlanner`, from
:func:`pomdpjax.solvers.pouct.pouct_for_time` or
:func:`pomdpjax.solvers.pomcp.pomcp_for_time`) reads the clock between its
compiled chunks, so it runs outside ``jit``: :func:`evaluate_by_time` steps each
episode in Python, one at a time, with the environment's step and the belief
update jit-compiled once. Episode ``i`` starts from ``jax.random.fold_in(key, i)``
as in :func:`pomdpjax.evaluate`; the number of simulations a step gets depends on
the machine, so results are not reproducible bit for bit.

Example::

    planner = pouct_for_time(0.05, max_depth=10, exploration_const=50.0)
    res = evaluate_by_time(jax.random.key(0), tiger, tiger, b0, planner,
                           num_episodes=10, max_steps=20)
    res.summary["mean_num_sims"]     # simulations that fit 0.05 s, per step
"""
from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from pomdpjax._engine import EvalResult
from pomdpjax._episode import check_count, check_models_match, episode_keys
from pomdpjax._report import run_summary, warn_flagged
from pomdpjax.models.base import check_key

__all__ = ["evaluate_by_time"]


def _jitted(env_model: Any, agent_model: Any, planner: Any) -> tuple:
    """The episode's start and environment step, each compiled once."""

    @jax.jit
    def start(key, belief):
        k_s, k_p = jax.random.split(key)
        return env_model.init_state(k_s), planner.init(k_p, agent_model, belief)

    @jax.jit
    def env_step(key, state, action):
        return env_model.step(key, state, action)

    return start, env_step


def _episode(key, env_model, agent_model, belief0, planner, max_steps, fns) -> dict:
    """One episode; returns its returns, steps and summed planner info."""
    start, env_step = fns
    k_b, k_start, k_run = jax.random.split(key, 3)
    belief = belief0(k_b) if callable(belief0) else belief0
    state, ps = start(k_start, belief)
    gamma = float(env_model.discount)
    disc = ret = 0.0
    sums = {"num_sims": 0.0, "tree_full": 0.0}
    steps, done = 0, bool(env_model.is_terminal(state))
    while steps < max_steps and not done:
        k_plan, k_env, k_upd = jax.random.split(jax.random.fold_in(k_run, steps), 3)
        action, ps, info = planner.plan(k_plan, agent_model, belief, ps)
        out = env_step(k_env, state, action)
        belief, ps = planner.update(k_upd, agent_model, belief, ps, action, out.observation)
        r = float(out.reward)
        disc += gamma ** steps * r
        ret += r
        sums["num_sims"] += float(info["num_sims"])
        sums["tree_full"] += float(info["tree_full"])
        state, done, steps = out.next_state, bool(out.done), steps + 1
    return {"discounted": disc, "return": ret, "steps": steps, "terminated": done, **sums}


def evaluate_by_time(key: jax.Array, env_model: Any, agent_model: Any, belief0: Any,
                     planner: Any, num_episodes: int, max_steps: int,
                     warn: bool = True) -> EvalResult:
    """Evaluate a planner that plans by wall-clock time, one episode at a time.

    Args:
      key: a ``jax.random`` key; episode ``i`` uses ``fold_in(key, i)``.
      env_model, agent_model: the environment's and the agent's models (same
        action count and observation structure).
      belief0: the agent's initial belief, or a function ``key -> belief``.
      planner: a :class:`~pomdpjax.solvers.timed.TimedPlanner` (any object with
        ``init``, a host-side ``plan`` returning ``num_sims`` and ``tree_full`` in
        its info, and ``update``).
      num_episodes, max_steps: positive integers.
      warn: a ``RuntimeWarning`` for full trees (as :func:`pomdpjax.evaluate`).

    Returns:
      An :class:`~pomdpjax.simulate.EvalResult` (``info`` empty; ``info_sums``
      holds ``num_sims`` and ``tree_full`` per episode). ``summary["compile_s"]``
      is a warm-up step run before the timed episodes (its compilation and one
      step's budget); ``summary["run_s"]`` the episodes' wall time.
    """
    check_key(key)
    n, T = check_count("num_episodes", num_episodes), check_count("max_steps", max_steps)
    check_models_match(env_model, agent_model)
    fns = _jitted(env_model, agent_model, planner)
    t0 = time.perf_counter()
    _episode(jax.random.key(0), env_model, agent_model, belief0, planner, 1, fns)   # compile
    compile_s = time.perf_counter() - t0
    keys = episode_keys(key, 0, n)
    t0 = time.perf_counter()
    eps = [_episode(keys[i], env_model, agent_model, belief0, planner, T, fns) for i in range(n)]
    run_s = time.perf_counter() - t0
    col = lambda k, dt=np.float32: np.asarray([e[k] for e in eps], dt)   # noqa: E731
    sums = {"num_sims": col("num_sims"), "tree_full": col("tree_full")}
    steps = col("steps", np.int32)
    summary = run_summary(col("discounted"), col("return"), steps, sums,
                          np.zeros(n, np.int32), compile_s=compile_s, run_s=run_s,
                          steps_done=float(steps.sum()), sims_done=float(sums["num_sims"].sum()),
                          devices=1, processes=1, chunk_size=1,
                          time_per_step=float(getattr(planner, "time_limit_s", float("nan"))))
    if warn:
        warn_flagged(summary)
    return EvalResult(col("discounted"), col("return"), steps, {}, summary,
                      terminated=col("terminated", bool), invalid_actions=np.zeros(n, np.int32),
                      info_sums=sums, index=np.arange(n), computed=np.ones(n, bool))
