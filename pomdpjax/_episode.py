"""The episode kernels: one episode as a ``lax.scan``, a batch of episodes as one
early-exiting ``lax.while_loop``, and the checks they apply.

An episode is one ``lax.scan`` over the control loop::

    plan (agent model, belief) -> act -> environment step (T, R, O) -> belief update

It is terminal-aware: once the environment reaches a terminal state nothing changes
any more (state, belief and planner state are frozen, rewards are zero, ``active``
is ``False``). Episode ``i`` of an evaluation uses the key
``jax.random.fold_in(key, i)``, so results do not depend on chunking, batching or
sharding.

Actions follow the environment's action spec (:mod:`pomdpjax.models.specs`).
With ``Discrete(n)`` the planner's action must have an integer dtype: any other
dtype is a ``TypeError`` when the episode is traced. An integer action outside
``[0, n)`` cannot be refused inside ``jit``; it is clipped into the range before
it reaches the agent's belief update or the environment (never used to index out
of bounds) and the step counts in the episode's ``invalid_actions``. With a
``Box`` spec the action is cast to its dtype and clipped into ``[low, high]``,
and counted the same way.
``evaluate`` and ``run_batch`` report the total as ``invalid_action_steps`` in
their summary and warn.

Beliefs that report ``num_invented`` (particle beliefs: slots filled without a
matching proposal) add it to the step's info, with ``belief_depleted`` (1 where
every particle was invented: the observation matched no proposal), whenever the
planner updates the belief.

The public names are re-exported by :mod:`pomdpjax.simulate`.
"""
from __future__ import annotations

import functools
import operator
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.protocol import model_action_spec
from pomdpjax.models.specs import Discrete, check_compatible
from pomdpjax.policies import Planner

__all__ = ["Episode", "run_episode", "episode_keys", "make_batch_runner", "check_count",
           "check_models_match", "episode_bytes"]


class Episode(NamedTuple):
    """One rolled-out episode (leading axis ``T = max_steps`` on per-step fields).

    Attributes:
      actions: int32[T]; rewards: float32[T] (zero after termination);
      observations: pytree with leading axis T; active: bool[T], the step was
      taken (the episode had not yet terminated); info: dict of float32[T] scalar
      diagnostics from the planner (and from the belief, see the module docstring);
      discounted_return: float32, ``Σ_t γ^t r_t`` with the environment's γ;
      undiscounted_return: float32; steps: int32, steps taken;
      terminated: bool, a terminal state was reached;
      invalid_actions: int32, steps whose planner action was outside
      ``[0, num_actions)`` (clipped into it; see the module docstring).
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
    invalid_actions: Any = 0


# ----- argument checks ---------------------------------------------------------------

def check_count(name: str, value: Any) -> int:
    """``value`` as a positive ``int``; anything else (0, -1, 10.5, ``True``, "3") is a
    ``ValueError`` naming ``name``."""
    try:
        n = None if isinstance(value, (bool, np.bool_)) else operator.index(value)
    except TypeError:
        n = None
    if n is None or n <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(n)


def _check_max_steps(max_steps: Any) -> int:
    return check_count("max_steps", max_steps)


def _action_spec(model: Any) -> Any:
    """The model's action spec (``Discrete`` or ``Box``), or ``None`` where it
    declares neither an ``action_spec`` nor a ``num_actions``."""
    try:
        return model_action_spec(model)
    except AttributeError:
        return None


def check_models_match(env_model: Any, agent_model: Any) -> None:
    """Raise ``ValueError`` when the agent's model cannot plan for the environment:
    another action spec (number of actions) or observations of another structure,
    shape or dtype (:func:`pomdpjax.models.specs.check_compatible`, through
    ``jax.eval_shape``: nothing is run). Models that declare no action spec, or
    whose observations cannot be traced without running them, are not compared
    (the run itself reports what is wrong with them)."""
    if env_model is agent_model:
        return
    try:
        check_compatible(env_model, agent_model)
    except ValueError:
        raise
    except Exception:  # noqa: BLE001 - not comparable without running: the run reports
        return


def _checked_action(action: Any, spec: Any) -> tuple[jax.Array, jax.Array]:
    """``(action to execute, out of range?)`` under the environment's action spec.

    ``Discrete(n)``: an integer dtype is required (``TypeError`` at trace time);
    an integer outside ``[0, n)`` is clipped into it. ``Box``: the action is cast
    to the box's dtype (its shape must match) and clipped into ``[low, high]``
    (NaN becomes the box's placeholder). Without a spec the action is cast to
    int32, as models without one expect.
    """
    a = jnp.asarray(action)
    if spec is None:
        return a.astype(jnp.int32), jnp.zeros((), bool)
    if isinstance(spec, Discrete):
        if not jnp.issubdtype(a.dtype, jnp.integer):
            raise TypeError(f"the planner returned an action of dtype {a.dtype}: expected an "
                            f"integer action in [0, {spec.n}) (the environment's action spec is "
                            f"{spec})")
        a = a.astype(jnp.int32)
        return jnp.clip(a, 0, spec.n - 1), ~spec.contains(a)
    if tuple(a.shape) != tuple(spec.shape):
        raise TypeError(f"the planner returned an action of shape {tuple(a.shape)}: expected "
                        f"{tuple(spec.shape)} (the environment's action spec is {spec})")
    a = spec.cast(a)
    bad = ~spec.contains(a)
    low = jnp.asarray(spec.low_array, a.dtype)
    high = jnp.asarray(spec.high_array, a.dtype)
    return jnp.where(jnp.isnan(a), spec.zeros(), jnp.clip(a, low, high)), bad


def _scalar_info(info: Any) -> dict:
    if not isinstance(info, dict):
        return {}
    return {k: jnp.asarray(v, jnp.float32) for k, v in info.items()
            if hasattr(v, "shape") and jnp.ndim(v) == 0}


def _belief_info(new: Any, old: Any) -> dict:
    """``num_invented`` and ``belief_depleted`` of an updated particle belief."""
    inv = getattr(new, "num_invented", None)
    if new is old or inv is None or jnp.ndim(inv) != 0:
        return {}
    out = {"num_invented": jnp.asarray(inv, jnp.float32)}
    try:
        n = int(new.num_particles)
    except Exception:  # noqa: BLE001 - a belief without a particle count
        return out
    out["belief_depleted"] = (jnp.asarray(inv) >= n).astype(jnp.float32)
    return out


def _resolve_belief(belief0: Any, key: jax.Array) -> Any:
    return belief0(key) if callable(belief0) else belief0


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
    action, bad = _checked_action(action, _action_spec(env_model))
    out = env_model.step(k_env, st, action)
    b2, ps3 = planner.update(k_upd, agent_model, b, ps2, action, out.observation)
    info = {**_scalar_info(info), **_belief_info(b2, b)}
    return (out.next_state, b2, ps3, jnp.asarray(out.done, bool), action,
            jnp.asarray(out.reward, jnp.float32), out.observation, info, bad)


def _episode_step(env_model, agent_model, planner, gamma, streams, carry, t, use_cond):
    """One step of the control loop; frozen (zeros out, carry kept) once done.

    ``use_cond`` picks ``lax.cond`` (a single unbatched episode skips the work
    after termination) or ``where`` selects (what ``cond`` becomes under ``vmap``
    anyway: both are computed). Both give the same values.
    Returns ``(carry, (action, reward, observation, active, info, γ^t r, invalid))``.
    """
    st, b, ps, done, g = carry
    active = functools.partial(_active_step, env_model, agent_model, planner, streams, t)
    if use_cond:
        shapes = jax.eval_shape(active, st, b, ps)

        def idle(st, b, ps):
            z = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[4:])
            return (st, b, ps, jnp.asarray(True)) + z

        st2, b2, ps2, d2, a, r, o, info, bad = jax.lax.cond(done, idle, active, st, b, ps)
    else:
        st2, b2, ps2, d2, a, r, o, info, bad = active(st, b, ps)
        # A leaf the step returned unchanged (the belief of a planner that does not
        # update it) needs no select: skipping it keeps an unbatched belief unbatched.
        keep = lambda new, old: jax.tree_util.tree_map(
            lambda n, o_: n if n is o_ else jnp.where(done, o_, n), new, old)
        zero = lambda x: jax.tree_util.tree_map(lambda v: jnp.where(done, jnp.zeros_like(v), v), x)
        st2, b2, ps2 = keep(st2, st), keep(b2, b), keep(ps2, ps)
        a, r, o, info, bad = zero(a), zero(r), zero(o), zero(info), zero(bad)
    out = (a, r, o, ~done, info, g * r, bad)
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
      agent_model: the model the agent plans and filters with: the same number of
        actions and the same observation structure as ``env_model``.
      belief0: the agent's initial belief, or a function ``key -> belief``.
      planner: a :class:`pomdpjax.policies.Planner`; its actions must be integers
        (see the module docstring for out-of-range actions).
      max_steps: static episode length cap (a positive int).

    Returns:
      An :class:`Episode`.

    Raises:
      ValueError: ``max_steps`` is not a positive integer; the models do not match.
      TypeError: the planner's action has a non-integer dtype (when traced).
    """
    T = _check_max_steps(max_steps)
    check_models_match(env_model, agent_model)
    carry0, streams = _episode_start(key, env_model, agent_model, belief0, planner)
    gamma = float(env_model.discount)
    zero = jnp.zeros((), jnp.float32)

    def body(c, t):
        carry, disc, ret = c
        carry, out = _episode_step(env_model, agent_model, planner, gamma, streams, carry, t, True)
        a, r, o, active, info, dr, bad = out
        # Returns are accumulated step by step, in the same order as the batch
        # runner, so both give bit-identical sums.
        return (carry, disc + dr, ret + r), (a, r, o, active, info, bad)

    ((_, _, _, done, _), disc, ret), (acts, rews, obs, active, info, bad) = jax.lax.scan(
        body, (carry0, zero, zero), jnp.arange(T, dtype=jnp.uint32))
    return Episode(acts, rews, obs, active, info, disc, ret,
                   active.sum().astype(jnp.int32), done, bad.sum().astype(jnp.int32))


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
    Invalid actions are counted in the carry, like the steps.
    """
    gamma = float(env_model.discount)
    B = keys.shape[0]
    carry, streams = jax.vmap(
        lambda k: _episode_start(k, env_model, agent_model, belief0, planner))(keys)
    step = jax.vmap(
        lambda c, s, t: _episode_step(env_model, agent_model, planner, gamma, s, c, t, False),
        in_axes=(0, 0, None))
    t0 = jnp.zeros((), jnp.uint32)
    a, r, _, act, info, _, _ = jax.eval_shape(step, carry, streams, t0)[1]
    rec = (a, r, act, info) if per_step else ((), (), (), info)
    bufs = jax.tree_util.tree_map(lambda s: jnp.zeros((T,) + s.shape, s.dtype), rec)
    zf, zi = jnp.zeros((B,), jnp.float32), jnp.zeros((B,), jnp.int32)

    def cond(c):
        t, carry = c[0], c[1]
        return (t < T) & jnp.any(~carry[3])

    def body(c):
        t, carry, disc, ret, steps, invalid, bufs = c
        carry, (a, r, _, act, info, dr, bad) = step(carry, streams, t)
        vals = (a, r, act, info) if per_step else ((), (), (), info)
        bufs = jax.tree_util.tree_map(
            lambda buf, v: jax.lax.dynamic_update_index_in_dim(buf, v, t, axis=0), bufs, vals)
        return (t + 1, carry, disc + dr, ret + r, steps + act.astype(jnp.int32),
                invalid + bad.astype(jnp.int32), bufs)

    _, carry, disc, ret, steps, invalid, bufs = jax.lax.while_loop(
        cond, body, (t0, carry, zf, zf, zi, zi, bufs))
    a, r, act, info = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), bufs)
    return Episode(a, r, (), act, info, disc, ret, steps, carry[3], invalid)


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
    check_models_match(env_model, agent_model)
    run = functools.partial(_batched_episodes, env_model, agent_model, belief0, planner, T,
                            bool(per_step))
    devices = list(devices) if devices is not None else jax.local_devices()
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.asarray(devices), ("episodes",))
        spec = jax.sharding.PartitionSpec("episodes")
        run = jax.shard_map(run, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return jax.jit(run)


def episode_bytes(env_model, agent_model, belief0, planner) -> int:
    """Bytes of one episode's loop carry (state, belief, planner state)."""
    shapes = jax.eval_shape(
        lambda k: _episode_start(k, env_model, agent_model, belief0, planner)[0],
        jax.random.key(0))
    return int(sum(np.prod(s.shape, dtype=np.int64) * s.dtype.itemsize
                   for s in jax.tree_util.tree_leaves(shapes)))
