"""The episode runner and batched evaluation over seeds.

An episode is one ``lax.scan`` over the paper's control loop::

    plan (agent model, belief) -> act -> environment step (T, R, O) -> belief update

It is terminal-aware: once the environment reaches a terminal state nothing changes
any more (state, belief and planner state are frozen, rewards are zero, ``active``
is ``False``). Episode ``i`` of an evaluation uses the key
``jax.random.fold_in(key, i)``, so results do not depend on chunking, batching or
sharding: the same seeds give the same episodes, one by one or ten thousand at once.

Evaluation departs from the sketch's "``vmap`` of the episode ``scan``": it runs one
``lax.while_loop`` over time around a ``vmap``-ed step (the same step function), so
a batch stops when its last episode terminates, and it carries running sums instead
of per-step arrays. The results are the same, bit for bit; it is faster (see
``docs/performance.md``).
"""
from __future__ import annotations

import functools
import math
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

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


def _check_max_steps(max_steps: Any) -> int:
    if int(max_steps) <= 0:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    return int(max_steps)


# ----- one episode: start and step, shared by run_episode and the batch runner -----
# Key layout. ``key`` splits into (state, belief, planner-init, loop) keys; the loop
# key splits into three streams (plan, env, update) and step ``t`` of a stream uses
# ``fold_in(stream, t)``. Each per-step key is then one Threefry block, and a stream
# that a planner never reads (the random policy's update key, say) is removed by
# dead-code elimination instead of being split off and thrown away.


def _episode_start(key, env_model, agent_model, belief0, planner):
    """``(carry, streams)`` at t = 0: carry ``(state, belief, planner_state, done,
    γ^t)``, streams the (plan, env, update) root keys."""
    k_state, k_belief, k_pinit, k_loop = jax.random.split(key, 4)
    state = env_model.init_state(k_state)
    belief = _resolve_belief(belief0, k_belief)
    pstate = planner.init(k_pinit, agent_model, belief)
    done0 = jnp.asarray(env_model.is_terminal(state), bool)
    carry = (state, belief, pstate, done0, jnp.asarray(1.0, jnp.float32))
    return carry, tuple(jax.random.split(k_loop, 3))


def _active_step(env_model, agent_model, planner, streams, t, st, b, ps):
    k_plan, k_env, k_upd = (jax.random.fold_in(k, t) for k in streams)
    action, ps2, info = planner.plan(k_plan, agent_model, b, ps)
    action = jnp.asarray(action, jnp.int32)
    out = env_model.step(k_env, st, action)
    b2, ps3 = planner.update(k_upd, agent_model, b, ps2, action, out.observation)
    return (out.next_state, b2, ps3, jnp.asarray(out.done, bool), action,
            jnp.asarray(out.reward, jnp.float32), out.observation, _scalar_info(info))


def _episode_step(env_model, agent_model, planner, gamma, streams, carry, t, use_cond):
    """One step of the control loop; frozen (zeros out, carry kept) once done.

    ``use_cond`` picks ``lax.cond`` (a single unbatched episode skips the work
    after termination) or ``where`` selects (what ``cond`` becomes under ``vmap``
    anyway: both are computed). Both give the same values.
    Returns ``(carry, (action, reward, observation, active, info, γ^t r))``.
    """
    st, b, ps, done, g = carry
    active = functools.partial(_active_step, env_model, agent_model, planner, streams, t)
    if use_cond:
        shapes = jax.eval_shape(active, st, b, ps)

        def idle(st, b, ps):
            z = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[4:])
            return (st, b, ps, jnp.asarray(True)) + z

        st2, b2, ps2, d2, a, r, o, info = jax.lax.cond(done, idle, active, st, b, ps)
    else:
        st2, b2, ps2, d2, a, r, o, info = active(st, b, ps)
        # A leaf the step returned unchanged (the belief of a planner that does not
        # update it) needs no select: skipping it keeps an unbatched belief unbatched.
        keep = lambda new, old: jax.tree_util.tree_map(
            lambda n, o_: n if n is o_ else jnp.where(done, o_, n), new, old)
        zero = lambda x: jax.tree_util.tree_map(lambda v: jnp.where(done, jnp.zeros_like(v), v), x)
        st2, b2, ps2 = keep(st2, st), keep(b2, b), keep(ps2, ps)
        a, r, o, info = zero(a), zero(r), zero(o), zero(info)
    out = (a, r, o, ~done, info, g * r)
    return (st2, b2, ps2, d2 | done, g * gamma), out


def run_episode(
    key: jax.Array,
    env_model: Any,
    agent_model: Any,
    belief0: Any,
    planner: Planner,
    max_steps: int,
) -> Episode:
    """Roll out one episode of at most ``max_steps`` steps (one ``lax.scan``).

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
    T = _check_max_steps(max_steps)
    carry0, streams = _episode_start(key, env_model, agent_model, belief0, planner)
    gamma = float(env_model.discount)
    zero = jnp.zeros((), jnp.float32)

    def body(c, t):
        carry, disc, ret = c
        carry, out = _episode_step(env_model, agent_model, planner, gamma, streams, carry, t, True)
        a, r, o, active, info, dr = out
        # Returns are accumulated step by step, in the same order as the batch
        # runner, so both give bit-identical sums.
        return (carry, disc + dr, ret + r), (a, r, o, active, info)

    ((_, _, _, done, _), disc, ret), (acts, rews, obs, active, info) = jax.lax.scan(
        body, (carry0, zero, zero), jnp.arange(T, dtype=jnp.uint32))
    return Episode(acts, rews, obs, active, info, disc, ret,
                   active.sum().astype(jnp.int32), done)


@functools.partial(jax.jit, static_argnums=2)
def _episode_keys(key: jax.Array, start: jax.Array, count: int) -> jax.Array:
    idx = start + jnp.arange(count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)


def episode_keys(key: jax.Array, start: int, count: int) -> jax.Array:
    """Keys of episodes ``start .. start+count-1``: ``fold_in(key, i)``.

    Compiled once per ``count`` (``start`` is an argument), so the chunk loop of
    :func:`evaluate` does not pay an eager ``vmap`` per chunk.
    """
    return _episode_keys(key, jnp.asarray(start, jnp.uint32), int(count))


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


def _batched_episodes(env_model, agent_model, belief0, planner, T, per_step, keys):
    """``keys[B] -> Episode`` (leading axis B, no observations), early-exiting.

    Equal to ``vmap(run_episode)`` value for value (the same start and step
    functions, returns accumulated in the same order), but written as one
    ``lax.while_loop`` over ``t`` around a ``vmap``-ed step: it stops as soon as
    every episode of the batch has reached a terminal state, where a ``scan``
    would run all ``max_steps`` of selects. Returns and step counts are carried as
    running sums; only the planner's scalar ``info`` (and, with ``per_step``, the
    actions, rewards and active flags) is written per step, into zero-initialised
    time-major ``[T, B]`` buffers (what idle steps emit), transposed at the end.
    Writing ``[B, T]`` buffers along axis 1 inside the loop measured twice as slow.
    """
    gamma = float(env_model.discount)
    B = keys.shape[0]
    carry, streams = jax.vmap(
        lambda k: _episode_start(k, env_model, agent_model, belief0, planner))(keys)
    step = jax.vmap(
        lambda c, s, t: _episode_step(env_model, agent_model, planner, gamma, s, c, t, False),
        in_axes=(0, 0, None))
    t0 = jnp.zeros((), jnp.uint32)
    a, r, _, act, info, _ = jax.eval_shape(step, carry, streams, t0)[1]
    rec = (a, r, act, info) if per_step else ((), (), (), info)
    bufs = jax.tree_util.tree_map(lambda s: jnp.zeros((T,) + s.shape, s.dtype), rec)
    zf, zi = jnp.zeros((B,), jnp.float32), jnp.zeros((B,), jnp.int32)

    def cond(c):
        t, carry = c[0], c[1]
        return (t < T) & jnp.any(~carry[3])

    def body(c):
        t, carry, disc, ret, steps, bufs = c
        carry, (a, r, _, act, info, dr) = step(carry, streams, t)
        vals = (a, r, act, info) if per_step else ((), (), (), info)
        bufs = jax.tree_util.tree_map(
            lambda buf, v: jax.lax.dynamic_update_index_in_dim(buf, v, t, axis=0), bufs, vals)
        return t + 1, carry, disc + dr, ret + r, steps + act.astype(jnp.int32), bufs

    _, carry, disc, ret, steps, bufs = jax.lax.while_loop(
        cond, body, (t0, carry, zf, zf, zi, bufs))
    a, r, act, info = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), bufs)
    return Episode(a, r, (), act, info, disc, ret, steps, carry[3])


def make_batch_runner(env_model, agent_model, belief0, planner, max_steps,
                      devices: Sequence[Any] | None = None, per_step: bool = False) -> Callable:
    """A jitted ``keys[B] -> Episode`` (batched, observations dropped).

    The episode's ``discounted_return``, ``undiscounted_return``, ``steps``,
    ``terminated`` (``[B]``) and ``info`` (``[B, T]`` per key) are always there;
    ``actions``, ``rewards`` and ``active`` (``[B, T]``) only with ``per_step``
    (else ``()``), since evaluation does not need them and they cost a write per
    step.

    Args:
      devices: devices to split the batch over (``B`` must be a multiple of their
        number); default ``jax.local_devices()``. With several devices each runs
        its share of the batch with its own early exit (``shard_map``), with no
        communication between them. On CPU, ``XLA_FLAGS=
        --xla_force_host_platform_device_count=<cores>`` (set before JAX starts)
        makes one device per core, which is how a batch uses several cores.
    """
    T = _check_max_steps(max_steps)
    run = functools.partial(_batched_episodes, env_model, agent_model, belief0, planner, T,
                            bool(per_step))
    devices = list(devices) if devices is not None else jax.local_devices()
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.asarray(devices), ("episodes",))
        spec = jax.sharding.PartitionSpec("episodes")
        run = jax.shard_map(run, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return jax.jit(run)


def _chunking(n: int, chunk_size: int | None, num_devices: int,
              max_chunk: int = 0) -> int:
    """Episodes per compiled batch: ``chunk_size``, or balanced chunks of at most
    ``max_chunk`` (10 000 seeds under a cap of 8 192: two chunks of 5 000 rather
    than 8 192 and a padded 8 192), rounded up to a multiple of the device count."""
    if chunk_size is None:
        chunks = -(-n // max_chunk)
        chunk = -(-n // chunks)
    else:
        chunk = int(chunk_size)
        if chunk <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    return -(-chunk // num_devices) * num_devices


def _episode_bytes(env_model, agent_model, belief0, planner) -> int:
    """Bytes of one episode's loop carry (state, belief, planner state)."""
    shapes = jax.eval_shape(
        lambda k: _episode_start(k, env_model, agent_model, belief0, planner)[0],
        jax.random.key(0))
    return int(sum(np.prod(s.shape, dtype=np.int64) * s.dtype.itemsize
                   for s in jax.tree_util.tree_leaves(shapes)))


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

    Args:
      key: base key; episode ``i`` uses ``fold_in(key, i)``. Its implementation
        is kept: ``jax.random.key(seed, impl="rbg")`` and the like are an opt-in
        (see ``docs/performance.md``; Threefry, the default, was as fast as any on CPU).
      env_model, agent_model, belief0, planner, max_steps: as in :func:`run_episode`.
      num_episodes: > 0.
      chunk_size: episodes per compiled batch. Default: balanced chunks of at most
        :data:`DEFAULT_MAX_CHUNK` episodes and at most :data:`CHUNK_BYTES` of loop
        carry. The last chunk is padded so that one compilation serves all chunks;
        the chunk is rounded up to a multiple of the number of devices.
      progress: optional ``callback(done, total)`` called after each chunk.
      devices: devices to split each chunk over (``shard_map``); default one
        device (splitting pays from about :data:`MIN_EPISODES_PER_DEVICE` episodes
        per device). Tree-search planners cannot be sharded this way on CPU with
        jax 0.10.2; :func:`pomdpjax.batch.run_batch` uses every core for any
        planner (see :func:`make_batch_runner`).

    Returns:
      :class:`EvalResult`; compile time is measured apart from run time. Results
      do not depend on ``chunk_size`` or ``devices``.
    """
    if int(num_episodes) <= 0:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes}")
    _check_max_steps(max_steps)
    check_key(key)
    n = int(num_episodes)
    if devices is None:
        # One device unless asked: a shard_map program cannot be lowered on CPU
        # with jax 0.10.2 when the planner draws from Philox keys (the tree
        # searches do), so the default must work for every planner.
        # pomdpjax.batch.run_batch (the command line's path) uses every core with
        # one program per device instead.
        devices = jax.local_devices()[:1]
    devices = list(devices)
    if chunk_size is None:
        per_episode = max(_episode_bytes(env_model, agent_model, belief0, planner), 1)
        cap = max(1, min(DEFAULT_MAX_CHUNK, CHUNK_BYTES // per_episode))
        chunk = _chunking(n, None, len(devices), cap)
    else:
        chunk = _chunking(n, chunk_size, len(devices))
    runner = make_batch_runner(env_model, agent_model, belief0, planner, max_steps, devices)
    t0 = time.perf_counter()
    try:
        compiled = runner.lower(episode_keys(key, 0, chunk)).compile()
    except Exception as e:  # XLA's lowering error names no argument: say what to do
        if len(devices) > 1 and "StableHLO" in str(e):
            raise RuntimeError(
                f"devices: this planner cannot be compiled as one program sharded over "
                f"{len(devices)} devices (XLA cannot lower its Philox random draws under "
                "a sharding); use pomdpjax.batch.run_batch, which runs one program per "
                "device, or devices=None") from e
        raise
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
    summary.update(compile_s=compile_s, run_s=run_s, chunk_size=chunk,
                   env_steps_per_s=summary["total_steps"] / max(run_s, 1e-12))
    info = {k: v for k, v in ep.info.items()}
    return EvalResult(ep.discounted_return, ep.undiscounted_return, ep.steps, info, summary)
