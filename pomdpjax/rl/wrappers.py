"""Composable wrappers of a :class:`~pomdpjax.rl.env.GymEnv`.

Each wrapper has the environment's six members (``default_params``, ``reset``,
``step``, ``action_space``, ``observation_space``, ``num_actions``, and ``name``)
and wraps any of them. The usual order, innermost first::

    env = GymEnv(model)                       # raw observations
    env = BeliefObservation(env)              # optional: belief features (reads raw observations)
    env = FlattenObservation(env)             # float32[D]
    env = PrevActionObservation(env)          # + one-hot previous action + first-step flag
    env = TimeLimit(env, max_steps)           # truncated = time >= max_steps
    env = AutoReset(env)                      # fresh reset when an episode ends

Wrappers that keep more state hold the inner state in an ``inner`` field;
:func:`~pomdpjax.rl.env.base_state` finds the :class:`EnvState` inside, whose
``time`` and ``last_action`` :class:`TimeLimit` and :class:`PrevActionObservation`
read (so both are correct on either side of :class:`AutoReset`).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import pytree_dataclass
from pomdpjax.rl import spaces
from pomdpjax.rl.env import _where, base_state

__all__ = ["Wrapper", "FlattenObservation", "PrevActionObservation", "TimeLimit", "AutoReset",
           "BeliefObservation", "BeliefState"]


class Wrapper:
    """Forwards every member to the wrapped environment ``env``."""

    def __init__(self, env: Any):
        for attr in ("reset", "step", "action_space", "observation_space", "default_params"):
            if not hasattr(env, attr):
                raise TypeError(f"{type(self).__name__}(env): env must be a GymEnv or a wrapper, "
                                f"got {type(env).__name__} (no {attr})")
        self.env = env

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"

    def __getattr__(self, name: str) -> Any:
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def default_params(self) -> Any:
        return self.env.default_params

    @property
    def name(self) -> str:
        return self.env.name

    @property
    def num_actions(self) -> int:
        return self.env.num_actions

    def action_space(self, params: Any = None) -> spaces.Space:
        return self.env.action_space(params)

    def observation_space(self, params: Any = None) -> spaces.Space:
        return self.env.observation_space(params)

    def reset(self, key: jax.Array, params: Any = None) -> tuple[Any, Any]:
        return self.env.reset(key, params)

    def step(self, key: jax.Array, state: Any, action: Any, params: Any = None) -> tuple:
        return self.env.step(key, state, action, params)


def _flat_box(space: spaces.Space) -> spaces.Box:
    low, high = space.flat_bounds()
    return spaces.Box(low, high, (space.flat_dim,), jnp.float32)


class FlattenObservation(Wrapper):
    """Observations as ``float32[obs_size]``: ``Discrete`` one-hot, arrays
    flattened, pytrees concatenated leaf by leaf (``spaces.Space.flatten``).

    Attributes:
      obs_size: the length ``D`` of the flat observation.
    """

    def __init__(self, env: Any):
        super().__init__(env)
        self._inner_space = env.observation_space()
        self._space = _flat_box(self._inner_space)
        self.obs_size = self._space.flat_dim

    def observation_space(self, params: Any = None) -> spaces.Box:
        self.env.observation_space(params)
        return self._space

    def reset(self, key: jax.Array, params: Any = None) -> tuple[jax.Array, Any]:
        obs, state = self.env.reset(key, params)
        return self._inner_space.flatten(obs), state

    def step(self, key: jax.Array, state: Any, action: Any, params: Any = None) -> tuple:
        obs, state, r, term, trunc, info = self.env.step(key, state, action, params)
        return self._inner_space.flatten(obs), state, r, term, trunc, info


class PrevActionObservation(Wrapper):
    """Appends the previous action (one-hot for ``Discrete`` actions, flattened
    otherwise; zeros at reset) and a first-step flag (1.0 at reset, else 0.0) to a
    flat observation: ``float32[D + A + 1]``. Both come from the
    :class:`~pomdpjax.rl.env.EnvState` (``last_action``, ``time == 0``).

    Raises:
      TypeError: the wrapped observations are not flat float vectors (wrap in
        :class:`FlattenObservation` first).
    """

    def __init__(self, env: Any):
        super().__init__(env)
        inner = env.observation_space()
        if not (isinstance(inner, spaces.Box) and len(inner.shape) == 1
                and jnp.issubdtype(inner.dtype, jnp.floating)):
            raise TypeError(f"PrevActionObservation(env): env must emit flat float32 observations, "
                            f"got {inner}; wrap it in FlattenObservation first")
        self._actions = env.action_space()
        a_low, a_high = self._actions.flat_bounds()
        low = np.concatenate([inner.low.astype(np.float32), np.minimum(a_low, 0.0), [0.0]])
        high = np.concatenate([inner.high.astype(np.float32), np.maximum(a_high, 0.0), [1.0]])
        self._space = spaces.Box(low, high, (low.size,), jnp.float32)
        self.obs_size = low.size

    def observation_space(self, params: Any = None) -> spaces.Box:
        self.env.observation_space(params)
        return self._space

    def _augment(self, obs: jax.Array, state: Any) -> jax.Array:
        s = base_state(state)
        first = s.time == 0
        prev = jnp.where(first, 0.0, self._actions.flatten(s.last_action))
        return jnp.concatenate([obs, prev, first.astype(jnp.float32)[None]])

    def reset(self, key: jax.Array, params: Any = None) -> tuple[jax.Array, Any]:
        obs, state = self.env.reset(key, params)
        return self._augment(obs, state), state

    def step(self, key: jax.Array, state: Any, action: Any, params: Any = None) -> tuple:
        obs, state, r, term, trunc, info = self.env.step(key, state, action, params)
        return self._augment(obs, state), state, r, term, trunc, info


class TimeLimit(Wrapper):
    """``truncated = time >= max_steps`` (or the wrapped env's truncated), with
    ``time`` the live steps since the reset (:class:`EnvState`'s)."""

    def __init__(self, env: Any, max_steps: int):
        super().__init__(env)
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps <= 0:
            raise ValueError(f"TimeLimit: max_steps must be a positive int, got {max_steps!r}")
        self.max_steps = int(max_steps)

    def step(self, key: jax.Array, state: Any, action: Any, params: Any = None) -> tuple:
        obs, state, r, term, trunc, info = self.env.step(key, state, action, params)
        trunc = trunc | (base_state(state).time >= self.max_steps)
        return obs, state, r, term, trunc, info


class AutoReset(Wrapper):
    """Starts a new episode when one ends (``terminated | truncated``).

    ``step`` splits its key in two (``k_step, k_reset = jax.random.split(key)``),
    steps the wrapped env with ``k_step`` and draws a fresh ``reset(k_reset)``;
    where the episode ended it returns the reset's observation and state, else the
    step's. ``reward``, ``terminated`` and ``truncated`` are the finishing step's,
    and ``info["final_observation"]`` is the step's own observation (before any
    reset). Each reset is a new draw of the initial state: never a cached one.
    """

    def step(self, key: jax.Array, state: Any, action: Any, params: Any = None) -> tuple:
        k_step, k_reset = jax.random.split(key)
        obs, nxt, r, term, trunc, info = self.env.step(k_step, state, action, params)
        obs0, state0 = self.env.reset(k_reset, params)
        done = term | trunc
        info = dict(info, final_observation=obs)
        return _where(done, obs0, obs), _where(done, state0, nxt), r, term, trunc, info


@pytree_dataclass
class BeliefState:
    """The state of a :class:`BeliefObservation`: the wrapped state and the belief.

    Attributes:
      inner: the wrapped environment's state.
      belief: the belief pytree, updated with every (action, observation).
    """

    inner: Any
    belief: Any


def _histogram(key: jax.Array, model: Any) -> Any:
    del key
    from pomdpjax.beliefs import Histogram

    return Histogram.from_model(model)


def _raw_space(env: Any) -> spaces.Space:
    """The observation space of the innermost environment."""
    while isinstance(env, Wrapper):
        env = env.env
    return env.observation_space()


class BeliefObservation(Wrapper):
    """Hands the policy ``features(belief)`` instead of the raw observation.

    The belief starts from ``belief_factory(key, model)`` at each reset and is
    updated with ``belief.update(key, model, action, observation)`` after every
    live step (it stays as it is on absorbing steps after termination). ``model``
    is ``agent_model`` when given, else, for an environment from the registry with
    an agent hook (``search3d-mjx-*``), :func:`pomdpjax.envs.make_agent`'s model,
    else the ``params`` of the call.

    Args:
      env: a :class:`GymEnv` (or a wrapper that keeps its raw observations).
      belief_factory: ``(key, model) -> belief``; default the registry's
        :func:`pomdpjax.envs.make_belief` for a registered environment, else
        ``Histogram.from_model`` (a model that enumerates its states, e.g. a
        ``.pomdp`` file).
      features: ``belief -> float32[D]``, default :func:`belief_features`.
      agent_model: the model beliefs are built and updated with (see above).

    ``reset`` and ``step`` split their key in two: the first half goes to the
    wrapped env, the second to the belief.

    Raises:
      TypeError: ``env``'s observations are not its raw model observations.
    """

    def __init__(self, env: Any, belief_factory: Callable[[jax.Array, Any], Any] | None = None,
                 features: Callable[[Any], jax.Array] | None = None, agent_model: Any = None):
        super().__init__(env)
        if env.observation_space() != _raw_space(env):
            raise TypeError("BeliefObservation(env): env must emit the model's raw observations "
                            f"(got {env.observation_space()}); put BeliefObservation innermost")
        name = getattr(env, "registry_name", None)
        from pomdpjax.envs import registry
        from pomdpjax.rl.features import belief_features

        if belief_factory is None:
            belief_factory = (_histogram if name is None else
                              (lambda key, model: registry.make_belief(name, key, model)))
        if agent_model is None and name is not None:
            agent = registry.make_agent(name, env.default_params)
            agent_model = None if agent is env.default_params else agent
        self._factory, self._agent = belief_factory, agent_model
        self._features = belief_features if features is None else features
        shape = jax.eval_shape(lambda k, m: self._features(belief_factory(k, self._model(m))),
                               jax.random.key(0), env.default_params)
        self._space = spaces.Box(None, None, tuple(shape.shape), jnp.float32)

    def _model(self, params: Any) -> Any:
        if self._agent is not None:
            return self._agent
        return self.env.default_params if params is None else params

    def observation_space(self, params: Any = None) -> spaces.Box:
        self.env.observation_space(params)
        return self._space

    def reset(self, key: jax.Array, params: Any = None) -> tuple[jax.Array, BeliefState]:
        k_env, k_b = jax.random.split(key)
        _, inner = self.env.reset(k_env, params)
        belief = self._factory(k_b, self._model(params))
        return self._obs(belief), BeliefState(inner, belief)

    def _obs(self, belief: Any) -> jax.Array:
        return jnp.asarray(self._features(belief), jnp.float32)

    def step(self, key: jax.Array, state: BeliefState, action: Any, params: Any = None) -> tuple:
        if not isinstance(state, BeliefState):
            raise TypeError(f"state must be the BeliefState that reset/step returned, got "
                            f"{type(state).__name__}")
        k_env, k_b = jax.random.split(key)
        was_done = base_state(state.inner).terminated
        obs, inner, r, term, trunc, info = self.env.step(k_env, state.inner, action, params)
        applied = base_state(inner).last_action
        new = state.belief.update(k_b, self._model(params), applied, obs)
        belief = _where(was_done, state.belief, new)
        return self._obs(belief), BeliefState(inner, belief), r, term, trunc, info
