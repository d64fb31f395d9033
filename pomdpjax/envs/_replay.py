"""Episode replays and frame helpers shared by the environments' pictures
(:mod:`pomdpjax.envs.mos.render`, :mod:`pomdpjax.envs.search3d.render`)."""
from __future__ import annotations

import functools
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Replay", "replay_from", "frame", "frame_title", "rgba"]


class Replay(NamedTuple):
    """A replayed episode (see :func:`replay_from`).

    Attributes:
      states: the states, leading axis ``T + 1`` (the start, then the state after
        each step; frozen after termination).
      beliefs: the beliefs, leading axis ``T + 1`` (the initial one first).
      actions: int32[T]; rewards: float32[T]; active: bool[T] (the step was taken).
    """

    states: Any
    beliefs: Any
    actions: jax.Array
    rewards: jax.Array
    active: jax.Array


def replay_from(model: Any, agent_model: Any, key: jax.Array, start_state: Any, belief0: Any,
                planner: Any, max_steps: int) -> Replay:
    """One episode from ``start_state``, keeping every state and belief.

    The control loop, key layout and freezing after termination are those of
    :func:`pomdpjax.run_episode` (one ``lax.scan``, compiled once per planner,
    length and shapes): with ``start_state`` the environment's start, the actions
    equal ``run_episode(key, model, agent_model, belief0, planner, max_steps)``'s.

    Args:
      model: the environment's model.  agent_model: the agent's.  key: PRNG key.
      start_state: the true start.  belief0: the initial belief (or a function
      ``key -> belief``).  planner: a :class:`~pomdpjax.policies.Planner`.
      max_steps: a positive int, the number of steps ``T``.
    """
    from pomdpjax._episode import _resolve_belief, check_count

    T = check_count("max_steps", max_steps)
    # run_episode's start splits (state, belief, planner-init, loop) keys.
    belief = _resolve_belief(belief0, jax.random.split(key, 4)[1])
    return _scan(model, agent_model, key, start_state, belief, planner, T)


@functools.partial(jax.jit, static_argnums=(5, 6))
def _scan(model, agent_model, key, start_state, belief, planner, T):
    from pomdpjax._episode import _episode_step

    _, _, k_pinit, k_loop = jax.random.split(key, 4)
    pstate = planner.init(k_pinit, agent_model, belief)
    done0 = jnp.asarray(model.is_terminal(start_state), bool)
    carry0 = (start_state, belief, pstate, done0, jnp.asarray(1.0, jnp.float32))
    streams = tuple(jax.random.split(k_loop, 3))
    gamma = float(model.discount)

    def body(carry, t):
        carry, (a, r, _, active, _, _, _) = _episode_step(
            model, agent_model, planner, gamma, streams, carry, t, True)
        return carry, (carry[0], carry[1], a, r, active)

    _, (sts, bels, acts, rews, active) = jax.lax.scan(body, carry0,
                                                      jnp.arange(T, dtype=jnp.uint32))
    cat = lambda first, rest: jax.tree_util.tree_map(  # noqa: E731
        lambda f, r: jnp.concatenate([jnp.asarray(f)[None], r]), first, rest)
    return Replay(cat(start_state, sts), cat(belief, bels), acts, rews, active)


def frame(tree: Any, t: int) -> Any:
    """Step ``t`` of a stacked pytree, as numpy (``None`` stays ``None``)."""
    return None if tree is None else jax.tree_util.tree_map(lambda x: np.asarray(x)[t], tree)


def frame_title(t: int, actions: Any, rewards: Any, names: Sequence[str]) -> str:
    """``"t = 3, after look+x (r = -1)"``: the step and the action and reward
    that led to it (``names``: the action names)."""
    text = f"t = {t}"
    if actions is not None and t >= 1:
        text += f", after {names[int(np.asarray(actions)[t - 1])]}"
    if rewards is not None and t >= 1:
        text += f" (r = {float(np.asarray(rewards)[t - 1]):g})"
    return text


def rgba(mask: np.ndarray, color: tuple[float, float, float, float]) -> np.ndarray:
    """float[..., 4]: ``color`` where ``mask``, transparent elsewhere."""
    img = np.zeros(mask.shape + (4,))
    img[mask] = color
    return img
