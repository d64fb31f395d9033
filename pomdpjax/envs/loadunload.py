"""Load/Unload (Meuleau, Kim, Kaelbling & Cassandra 1999).

A vehicle shuttles along a corridor of ``n`` cells (default 5): cell 0 is the
load end, cell ``n - 1`` the unload end. Actions (``int32``): ``0 LEFT`` (towards
the load end), ``1 RIGHT`` (towards the unload end); moving into an end wall is a
stay. Entering (or staying at) the load end loads the vehicle; arriving at the
unload end loaded unloads it and pays ``+1`` (``unload_reward``): the reward is
given on the transition that unloads, ``R(s, a, s') = 1`` iff ``s`` is loaded and
``s'`` is at the unload end. No other rewards, no terminal state, γ = 0.95.

Observations (``int32``): ``0`` at the load end, ``1`` in the middle, ``2`` at the
unload end (of the cell entered). Whether the vehicle is loaded is never observed,
so a good policy needs memory (or a belief).

Initial state: a uniformly random cell, unloaded.

State: :class:`LoadUnloadState` ``(position int32, loaded bool)``; index
``2 * position + loaded`` (``2n`` states, including the unreachable loaded state at
the unload end, kept so that the enumeration is a plain product).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.base import POMDP, check_action
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["LoadUnload", "LoadUnloadState", "make_loadunload", "LEFT", "RIGHT",
           "OBS_LOAD", "OBS_MIDDLE", "OBS_UNLOAD"]

LEFT, RIGHT = 0, 1
ACTIONS = ("left", "right")
OBS_LOAD, OBS_MIDDLE, OBS_UNLOAD = 0, 1, 2
OBSERVATIONS = ("load-end", "middle", "unload-end")


@pytree_dataclass
class LoadUnloadState:
    """Attributes: position int32 (0 .. n-1); loaded bool."""

    position: jax.Array
    loaded: jax.Array


@pytree_dataclass
class LoadUnload(POMDP):
    """Load/Unload (see the module docstring).

    Attributes: unload_reward (float32 leaf). Static: length (n >= 2), discount.
    """

    unload_reward: jax.Array
    length: int = static_field(default=5)
    discount: float = static_field(default=0.95)

    num_actions = 2
    num_obs = 3

    @property
    def num_states(self) -> int:
        return 2 * self.length

    def _next(self, state: LoadUnloadState, action: jax.Array) -> LoadUnloadState:
        a = jnp.asarray(action, jnp.int32)
        p2 = jnp.clip(state.position + jnp.where(a == RIGHT, 1, -1), 0, self.length - 1).astype(jnp.int32)
        loaded2 = jnp.where(p2 == 0, True, jnp.where(p2 == self.length - 1, False, state.loaded))
        return LoadUnloadState(p2, loaded2)

    def _obs_of(self, position: jax.Array) -> jax.Array:
        return jnp.where(position == 0, OBS_LOAD,
                         jnp.where(position == self.length - 1, OBS_UNLOAD, OBS_MIDDLE)).astype(jnp.int32)

    def init_state(self, key: jax.Array) -> LoadUnloadState:
        return LoadUnloadState(jax.random.randint(key, (), 0, self.length, dtype=jnp.int32),
                               jnp.asarray(False))

    def transition(self, key, state, action):
        """Deterministic; ``key`` is unused."""
        del key
        check_action(action, self.num_actions)
        return self._next(state, action)

    def observe(self, key, next_state, action):
        """Deterministic; ``key`` is unused."""
        del key
        return self._obs_of(next_state.position)

    def reward(self, state, action, next_state):
        check_action(action, self.num_actions)
        unloads = jnp.asarray(state.loaded, bool) & (next_state.position == self.length - 1)
        return jnp.where(unloads, self.unload_reward, 0.0).astype(jnp.float32)

    def step(self, key, state, action):
        check_action(action, self.num_actions)
        return super().step(key, state, action)

    def obs_key(self, observation):
        return jnp.asarray(observation, jnp.int32)

    def init_log_prob(self, state):
        return jnp.where(state.loaded, -jnp.inf, -np.log(self.length)).astype(jnp.float32)

    def transition_log_prob(self, next_state, state, action):
        nxt = self._next(state, action)
        ok = (next_state.position == nxt.position) & (next_state.loaded == nxt.loaded)
        return jnp.where(ok, 0.0, -jnp.inf).astype(jnp.float32)

    def obs_log_prob(self, observation, next_state, action):
        ok = jnp.asarray(observation, jnp.int32) == self._obs_of(next_state.position)
        return jnp.where(ok, 0.0, -jnp.inf).astype(jnp.float32)

    def state_index(self, state: LoadUnloadState) -> jax.Array:
        """int32 ``2 * position + loaded``."""
        return (2 * state.position + state.loaded.astype(jnp.int32)).astype(jnp.int32)

    def enumerate_states(self) -> LoadUnloadState:
        idx = np.arange(self.num_states)
        return LoadUnloadState(jnp.asarray(idx // 2, jnp.int32), jnp.asarray(idx % 2 == 1))

    def as_tabular(self):
        from pomdpjax.models.tabular import tabulate

        return tabulate(self, num_obs=3)


def make_loadunload(n: int = 5, unload_reward: float = 1.0, discount: float = 0.95) -> LoadUnload:
    """Build Load/Unload with a corridor of ``n >= 2`` cells."""
    if int(n) < 2:
        raise ValueError(f"n (corridor length) must be >= 2, got {n}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    return LoadUnload(jnp.asarray(unload_reward, jnp.float32), length=int(n), discount=float(discount))
