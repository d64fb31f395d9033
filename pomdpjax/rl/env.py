"""A pomdpjax model as a pure, gymnax-style RL environment.

``GymEnv(model)`` follows gymnax 1.0's calling convention; the environment's
parameters are the model pytree itself::

    env = pomdpjax.rl.make("tiger")
    params = env.default_params                         # the model
    obs, state = env.reset(key, params)                 # state: EnvState
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Every method is a pure function of its arguments (``jit``, ``vmap``, ``lax.scan``).
``reset`` draws ``params.init_state(key)`` and returns the *null observation*
(zeros of the observation space, clipped into a bounded box): a POMDP emits no
observation before its first action. ``step`` is the model's ``step`` (transition,
observe, reward) and ``terminated = params.is_terminal(next_state)``; ``truncated``
is always ``False`` here (:class:`~pomdpjax.rl.wrappers.TimeLimit` sets it).
Stepping a terminated state again leaves it where it is (absorbing): reward 0,
the null observation, ``terminated`` stays ``True``, ``time`` stops counting.

Checks: called eagerly, ``step`` raises ``ValueError`` / ``TypeError`` naming
``action`` when the action is outside :meth:`GymEnv.action_space`, and every
method raises ``TypeError`` naming ``params`` when the params pytree's structure
(its class, static fields and leaf layout) differs from ``default_params``'s; the
structure check also runs inside ``jit`` (it is static). Inside ``jit`` action
values cannot be checked: a ``Discrete`` action is clipped to ``[0, n - 1]`` and a
``Box`` action into its bounds before the model sees it.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.models.specs import get_action_spec, get_observation_spec, is_concrete
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.rl import spaces

__all__ = ["EnvState", "GymEnv", "make", "base_state"]


@pytree_dataclass
class EnvState:
    """The state of a :class:`GymEnv`.

    Attributes:
      state: the model's hidden state pytree.
      time: int32[], live steps taken since the reset.
      last_action: the last action taken (the action space's zero at reset; int32[]
        for ``Discrete`` actions).
      terminated: bool[], the model's ``is_terminal`` of ``state``.
    """

    state: Any
    time: jax.Array
    last_action: jax.Array
    terminated: jax.Array


def base_state(state: Any) -> EnvState:
    """The :class:`EnvState` inside a (wrapped) state: wrappers that keep more
    state hold the inner one in their ``inner`` field."""
    while not isinstance(state, EnvState):
        inner = getattr(state, "inner", None)
        if inner is None:
            raise TypeError(f"state must be an EnvState (or a wrapper state holding one), got "
                            f"{type(state).__name__}")
        state = inner
    return state


def _observation_space(model: Any) -> spaces.Space:
    """``from_spec(observation_spec)``; an integer scalar observation of a model
    with a positive ``num_obs`` is ``Discrete(num_obs)``."""
    spec = get_observation_spec(model)
    n = getattr(model, "num_obs", None)
    scalar_int = (isinstance(spec, jax.ShapeDtypeStruct) and spec.shape == ()
                  and jnp.issubdtype(spec.dtype, jnp.integer))
    if scalar_int and isinstance(n, int) and not isinstance(n, bool) and n > 0:
        return spaces.Discrete(n)
    return spaces.from_spec(spec)


def _where(cond: jax.Array, a: Any, b: Any) -> Any:
    """``a`` where ``cond`` else ``b``, leaf by leaf (``cond`` a bool scalar)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


class GymEnv:
    """A pomdpjax model as a gymnax-style environment (see the module docstring).

    Args:
      model: any pomdpjax model (``init_state``, ``step`` or ``transition`` /
        ``observe`` / ``reward``, ``is_terminal``, an action spec).
      name: the environment's name (default the model's class name).
      registry_name: the registry name the model came from (``None`` otherwise);
        :class:`~pomdpjax.rl.wrappers.BeliefObservation` reads its default belief
        from it.
    """

    def __init__(self, model: Any, name: str | None = None, registry_name: str | None = None):
        for attr in ("init_state", "step", "is_terminal"):
            if not callable(getattr(model, attr, None)):
                raise TypeError(f"GymEnv(model): model must be a pomdpjax model with {attr}(), "
                                f"got {type(model).__name__}")
        self._model = model
        self._treedef = jax.tree_util.tree_structure(model)
        self._action_space = spaces.from_spec(get_action_spec(model))
        self._obs_space = _observation_space(model)
        self._null_obs = self._obs_space.zeros()
        self._name = name or type(model).__name__
        self.registry_name = registry_name

    def __repr__(self) -> str:
        return f"GymEnv({self._name})"

    @property
    def default_params(self) -> Any:
        """The model this environment was built with."""
        return self._model

    @property
    def name(self) -> str:
        return self._name

    @property
    def num_actions(self) -> int:
        """The number of actions (``Discrete`` action spaces only)."""
        if not isinstance(self._action_space, spaces.Discrete):
            raise AttributeError(f"{self._name} has continuous actions ({self._action_space}): "
                                 "no num_actions; read action_space().shape")
        return self._action_space.n

    def action_space(self, params: Any = None) -> spaces.Space:
        """The actions ``step`` accepts (from the model's ``action_spec``)."""
        self._params(params)
        return self._action_space

    def observation_space(self, params: Any = None) -> spaces.Space:
        """The observations ``reset`` and ``step`` return (from the model's
        ``observation_spec``; ``Discrete(num_obs)`` for integer observations of a
        model with ``num_obs``)."""
        self._params(params)
        return self._obs_space

    def _params(self, params: Any) -> Any:
        if params is None:
            return self._model
        treedef = jax.tree_util.tree_structure(params)
        if treedef != self._treedef:
            text = str(treedef)
            text = text if len(text) <= 300 else text[:300] + "..."
            raise TypeError(f"params must have the tree structure of {self._name}'s default_params "
                            f"(a {type(self._model).__name__} with the same static fields), got "
                            f"{type(params).__name__} with structure {text}")
        return params

    def reset(self, key: jax.Array, params: Any = None) -> tuple[Any, EnvState]:
        """``(null observation, EnvState)`` with the hidden state drawn from
        ``params.init_state(key)``, ``time = 0`` and ``last_action`` the action
        space's zero."""
        params = self._params(params)
        s = params.init_state(key)
        state = EnvState(s, jnp.zeros((), jnp.int32), self._action_space.zeros(),
                         jnp.asarray(params.is_terminal(s), bool))
        return self._null_obs, state

    def _action(self, action: Any) -> jax.Array:
        """Check a concrete action (eager) or clip a traced one into the space."""
        space = self._action_space
        if is_concrete(action):
            get_action_spec(self._model).check(action, "action")
        if isinstance(space, spaces.Discrete):
            return jnp.clip(jnp.asarray(action, jnp.int32), 0, space.n - 1)
        a = jnp.asarray(action, space.dtype)
        return jnp.clip(a, jnp.asarray(space.low, a.dtype), jnp.asarray(space.high, a.dtype))

    def step(self, key: jax.Array, state: EnvState, action: Any, params: Any = None
             ) -> tuple[Any, EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """One step: ``(obs, state, reward float32[], terminated bool[], truncated
        bool[], info {})``. A terminated ``state`` is absorbing (reward 0, the null
        observation). ``key`` goes to the model's ``step`` as it is."""
        params = self._params(params)
        if not isinstance(state, EnvState):
            raise TypeError(f"state must be the EnvState that reset/step returned, got "
                            f"{type(state).__name__}")
        a = self._action(action)
        out = params.step(key, state.state, a)
        done = state.terminated
        live = ~done
        next_state = EnvState(_where(done, state.state, out.next_state),
                              state.time + live.astype(jnp.int32), a,
                              done | jnp.asarray(out.done, bool))
        obs = _where(done, self._null_obs, out.observation)
        reward = jnp.where(done, 0.0, out.reward).astype(jnp.float32)
        return obs, next_state, reward, next_state.terminated, jnp.zeros((), bool), {}


def make(name_or_path: str, **kwargs: Any) -> GymEnv:
    """A :class:`GymEnv` from a registry name (``pomdpjax.make(name, **kwargs)``)
    or a ``.pomdp`` / ``.pomdpx`` file path (``pomdpjax.models.io.load_model(path,
    **kwargs)``), as the command line reads ``--env``.

    Raises:
      ValueError: an unknown registry name (listing the valid ones).
      FileNotFoundError: a model file path that does not exist.
    """
    from pomdpjax.models import io as model_io

    name = str(name_or_path)
    if model_io.is_model_path(name):
        if not os.path.isfile(name):
            raise FileNotFoundError(f"make(name_or_path): no model file at {name!r}")
        return GymEnv(model_io.load_model(name, **kwargs), name=os.path.basename(name))
    from pomdpjax import envs

    return GymEnv(envs.make(name, **kwargs), name=name.lower(), registry_name=name.lower())
