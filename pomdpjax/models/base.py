"""The paper's parts, composed models and simulator-only models.

:class:`ComposedPOMDP` assembles a model from the parts (:class:`TransitionModel`,
:class:`ObservationModel`, :class:`RewardModel`, :class:`InitialStateModel`,
:class:`PolicyModel`); :class:`BlackboxPOMDP` wraps a simulator (the paper's G).
The protocol itself (:class:`POMDP`, :class:`Step`, the checks) lives in
:mod:`pomdpjax.models.protocol` and is re-exported here.

Both classes check their static fields at construction (``discount`` in (0, 1],
``num_actions`` a positive int, callables where functions are expected) and their
eager ``step`` range-checks a concrete action.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax import sampling
from pomdpjax.models.protocol import (POMDP, Action, Observation, PRNGKey, State, Step,
                                      check_action, check_key, is_concrete)
from pomdpjax.models.specs import Discrete, observation_shapes
from pomdpjax.models.tabular import tabulate
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = [
    "Step",
    "POMDP",
    "TransitionModel",
    "ObservationModel",
    "RewardModel",
    "PolicyModel",
    "InitialStateModel",
    "ComposedPOMDP",
    "BlackboxPOMDP",
    "check_action",
    "is_concrete",
    "check_key",
]


def _check_callable(owner: str, name: str, fn: Any, optional: bool) -> None:
    if fn is None and optional:
        return
    if not callable(fn):
        raise TypeError(f"{owner}: {name} must be a function, got {type(fn).__name__}")


# ----- the paper's parts -------------------------------------------------------
class TransitionModel:
    """T: ``sample(key, s, a) -> s'`` and, optionally, ``log_prob(s', s, a)``."""

    def sample(self, key: PRNGKey, state: State, action: Action) -> State:
        raise NotImplementedError

    def log_prob(self, next_state: State, state: State, action: Action) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} has no log_prob")


class ObservationModel:
    """O: ``sample(key, s', a) -> o`` and, optionally, ``log_prob(o, s', a)``."""

    def sample(self, key: PRNGKey, next_state: State, action: Action) -> Observation:
        raise NotImplementedError

    def log_prob(self, observation: Observation, next_state: State, action: Action) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} has no log_prob")

    def key(self, observation: Observation) -> jax.Array:
        """int32 key of an observation; default the observation if it is an int."""
        return POMDP.obs_key(self, observation)  # type: ignore[arg-type]


class RewardModel:
    """R: ``__call__(s, a, s') -> float32``."""

    def __call__(self, state: State, action: Action, next_state: State) -> jax.Array:
        raise NotImplementedError


class InitialStateModel:
    """The initial state distribution: ``sample(key)`` and optional ``log_prob(s)``."""

    def sample(self, key: PRNGKey) -> State:
        raise NotImplementedError

    def log_prob(self, state: State) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} has no log_prob")


class PolicyModel:
    """π: the action space, legal actions and the default rollout policy.

    ``legal(state) -> bool[A]``; ``rollout(key, state) -> action`` defaults to a
    uniform draw over the legal actions.
    """

    num_actions: int

    def legal(self, state: State) -> jax.Array:
        del state
        return jnp.ones((self.num_actions,), dtype=bool)

    def rollout(self, key: PRNGKey, state: State) -> Action:
        return sampling.pick(jax.random.uniform(key), self.legal(state))


@pytree_dataclass
class ComposedPOMDP(POMDP):
    """A model assembled from the paper's parts (each a pytree dataclass).

    Attributes:
      initial: an :class:`InitialStateModel`.
      transition_model: a :class:`TransitionModel`.
      observation_model: an :class:`ObservationModel`.
      reward_model: a :class:`RewardModel`.
      policy_model: a :class:`PolicyModel` (legal actions, rollout policy).
      num_actions: static int.
      discount: static float.
      terminal_fn: optional static ``state -> bool``.
      states: optional stacked pytree of every state (leading axis S), which
        makes the model enumerable (exact histogram beliefs, tabular export).
      num_obs: optional static number of observations when they are ``0..num_obs-1``
        (then ``observation_spec`` is ``Discrete(num_obs)`` and belief updates
        range-check observations).
    """

    initial: Any
    transition_model: Any
    observation_model: Any
    reward_model: Any
    policy_model: Any
    num_actions: int = static_field()
    discount: float = static_field()
    terminal_fn: Callable[[State], jax.Array] | None = static_field(default=None)
    states: Any = None
    num_obs: int | None = static_field(default=None)

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        if self.num_obs is not None and (isinstance(self.num_obs, bool)
                                         or not isinstance(self.num_obs, (int, np.integer))
                                         or self.num_obs <= 0):
            raise ValueError(f"{name}: num_obs must be a positive int or None, got {self.num_obs!r}")
        _check_callable(name, "terminal_fn", self.terminal_fn, optional=True)
        pn = getattr(self.policy_model, "num_actions", None)
        if isinstance(pn, (int, np.integer)) and not isinstance(pn, bool) and pn != self.num_actions:
            raise ValueError(f"{name}: policy_model.num_actions={pn} but num_actions="
                             f"{self.num_actions}: they must agree")

    @property
    def observation_spec(self) -> Any:
        """``Discrete(num_obs)`` when ``num_obs`` is given, else the shapes and
        dtypes of ``observe`` (``jax.eval_shape``)."""
        if self.num_obs is not None:
            return Discrete(self.num_obs)
        return observation_shapes(self)

    def init_state(self, key):
        return self.initial.sample(key)

    def init_log_prob(self, state):
        return self.initial.log_prob(state)

    def transition(self, key, state, action):
        return self.transition_model.sample(key, state, action)

    def transition_log_prob(self, next_state, state, action):
        return self.transition_model.log_prob(next_state, state, action)

    def observe(self, key, next_state, action):
        return self.observation_model.sample(key, next_state, action)

    def obs_log_prob(self, observation, next_state, action):
        return self.observation_model.log_prob(observation, next_state, action)

    def obs_key(self, observation):
        return self.observation_model.key(observation)

    def reward(self, state, action, next_state):
        return self.reward_model(state, action, next_state)

    def is_terminal(self, state):
        if self.terminal_fn is None:
            return jnp.asarray(False)
        return jnp.asarray(self.terminal_fn(state))

    def legal_actions(self, state):
        return self.policy_model.legal(state)

    def enumerate_states(self):
        if self.states is None:
            raise NotImplementedError("this ComposedPOMDP was built without `states`")
        return self.states

    def as_tabular(self):
        return tabulate(self)


@pytree_dataclass
class BlackboxPOMDP(POMDP):
    """A simulator-only model (the paper's G).

    Attributes:
      params: any pytree of parameters handed to the functions (a leaf: vmappable).
      init_fn: static ``(params, key) -> state``.
      step_fn: static ``(params, key, state, action) -> (next_state, obs, reward, done)``.
      num_actions: static int.
      discount: static float.
      obs_key_fn: optional static ``(params, obs) -> int32``.
      legal_fn: optional static ``(params, state) -> bool[A]``.

    ``transition`` and ``observe`` are not available separately; everything that
    only needs ``step`` (tree search, rejection particle filters, the runner) works.
    """

    params: Any
    init_fn: Callable = static_field()
    step_fn: Callable = static_field()
    num_actions: int = static_field()
    discount: float = static_field()
    obs_key_fn: Callable | None = static_field(default=None)
    legal_fn: Callable | None = static_field(default=None)

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        _check_callable(name, "init_fn", self.init_fn, optional=False)
        _check_callable(name, "step_fn", self.step_fn, optional=False)
        _check_callable(name, "obs_key_fn", self.obs_key_fn, optional=True)
        _check_callable(name, "legal_fn", self.legal_fn, optional=True)

    @property
    def observation_spec(self) -> Any:
        """Shapes and dtypes of ``step``'s observation (``jax.eval_shape``)."""
        return observation_shapes(self, use_step=True)

    def init_state(self, key):
        return self.init_fn(self.params, key)

    def step(self, key, state, action):
        """``Step`` from ``step_fn``; a concrete action is range-checked."""
        check_action(action, self.action_spec)
        s2, o, r, d = self.step_fn(self.params, key, state, action)
        return Step(s2, o, jnp.asarray(r, jnp.float32), jnp.asarray(d, bool))

    def transition(self, key, state, action):
        return self.step(key, state, action).next_state

    def observe(self, key, next_state, action):
        raise NotImplementedError(
            "BlackboxPOMDP has only step(key, state, action); observe(key, s', a) "
            "cannot be separated from the transition"
        )

    def reward(self, state, action, next_state):
        raise NotImplementedError("BlackboxPOMDP's rewards come from step()")

    def obs_key(self, observation):
        if self.obs_key_fn is None:
            return POMDP.obs_key(self, observation)
        return self.obs_key_fn(self.params, observation)

    def legal_actions(self, state):
        if self.legal_fn is None:
            return POMDP.legal_actions(self, state)
        return self.legal_fn(self.params, state)
