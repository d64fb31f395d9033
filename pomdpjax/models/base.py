"""The model protocol: a POMDP as pure functions over pytrees of arrays.

A model is a frozen pytree dataclass (see :mod:`pomdpjax.pytree`). Its numeric
parameters are leaves, so ``jax.vmap`` over a batch of models works (domain
randomisation, sensitivity studies) and ``jax.grad`` flows through the parts whose
maths is differentiable. Sizes and flags are static.

Required (generative) interface, the paper's T, O and R::

    init_state(key)                     -> state            # a draw from the initial distribution
    transition(key, state, action)      -> next_state       # s' ~ T(. | s, a)
    observe(key, next_state, action)    -> observation      # o  ~ O(. | s', a)
    reward(state, action, next_state)   -> float32 scalar   # R(s, a, s')
    is_terminal(state)                  -> bool scalar
    num_actions                         (static int)
    discount                            (static float in (0, 1])

Optional (explicit) interface, used by exact and weighted belief updates and by
offline solvers::

    legal_actions(state)                   -> bool[num_actions]
    transition_log_prob(next_state, state, action) -> float32
    obs_log_prob(observation, next_state, action)  -> float32
    init_log_prob(state)                   -> float32
    obs_key(observation)                   -> int32  (tree search branches on it)
    enumerate_states()                     -> stacked pytree, leading axis S
    as_tabular()                           -> TabularPOMDP

``step(key, state, action) -> Step`` (the paper's blackbox G) is derived from the
parts; a :class:`BlackboxPOMDP` gives it directly when only a simulator exists.
Planners and the episode runner only call ``step``, ``init_state``,
``is_terminal``, ``legal_actions`` and ``obs_key``, so they work on blackbox models.

Actions are ``int32`` scalars in ``[0, num_actions)``. States and observations are
any pytrees of arrays; a factored (object-oriented) state is a pytree whose leaves
carry a leading object axis.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import pytree_dataclass, static_field
from pomdpjax import sampling

PRNGKey = jax.Array
State = Any
Observation = Any
Action = jax.Array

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


class Step(NamedTuple):
    """One draw of the blackbox generative model G(s, a).

    Attributes:
      next_state: the successor state pytree.
      observation: the observation pytree emitted on entering ``next_state``.
      reward: float32 scalar ``R(s, a, s')``.
      done: bool scalar, ``is_terminal(next_state)``.
    """

    next_state: State
    observation: Observation
    reward: jax.Array
    done: jax.Array


def is_concrete(x: Any) -> bool:
    """True when ``x`` holds a value now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def check_action(action: Any, num_actions: int, name: str = "action") -> None:
    """Raise ``ValueError`` when a concrete ``action`` is outside ``[0, num_actions)``.

    Traced actions cannot be checked without a host sync and are left alone; every
    eager entry point (``Environment.step``, tabular models, the CLI) calls this.
    """
    if not is_concrete(action):
        return
    a = np.asarray(action)
    if not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name} must be an integer action index, got dtype {a.dtype}")
    bad = (a < 0) | (a >= num_actions)
    if np.any(bad):
        idx = np.argwhere(np.atleast_1d(bad))[0].tolist()
        val = np.atleast_1d(a)[tuple(idx)] if a.ndim else a
        where = f" at index {tuple(idx)}" if a.ndim else ""
        raise ValueError(
            f"{name}={int(val)}{where} is out of range: expected an integer in "
            f"[0, {num_actions})"
        )


def check_key(key: Any, name: str = "key") -> None:
    """Raise ``TypeError`` unless ``key`` is a JAX PRNG key (typed, or raw uint32[2])."""
    if not hasattr(key, "dtype"):
        raise TypeError(f"{name} must be a jax.random key (jax.random.key(seed)), got {type(key).__name__}")
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.ndim != 0:
            raise ValueError(f"{name} must be a single key, got a key array of shape {key.shape}")
        return
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise TypeError(f"{name} must be a jax.random key (jax.random.key(seed) or "
                        f"PRNGKey(seed)), got dtype {key.dtype} shape {key.shape}")


class POMDP:
    """Base class of every model, with the protocol's defaults.

    Subclasses are pytree dataclasses that define at least ``num_actions``,
    ``discount``, ``init_state``, ``transition``, ``observe`` and ``reward``.
    """

    num_actions: int
    discount: float

    # ----- required -----------------------------------------------------------
    def init_state(self, key: PRNGKey) -> State:
        raise NotImplementedError(f"{type(self).__name__} does not define init_state")

    def transition(self, key: PRNGKey, state: State, action: Action) -> State:
        raise NotImplementedError(f"{type(self).__name__} does not define transition")

    def observe(self, key: PRNGKey, next_state: State, action: Action) -> Observation:
        raise NotImplementedError(f"{type(self).__name__} does not define observe")

    def reward(self, state: State, action: Action, next_state: State) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} does not define reward")

    def is_terminal(self, state: State) -> jax.Array:
        """bool scalar; default: no state is terminal."""
        del state
        return jnp.asarray(False)

    # ----- optional -----------------------------------------------------------
    def legal_actions(self, state: State) -> jax.Array:
        """bool[num_actions] mask of the actions allowed in ``state``; default all."""
        del state
        return jnp.ones((self.num_actions,), dtype=bool)

    def obs_key(self, observation: Observation) -> jax.Array:
        """An int32 key that identifies ``observation`` (for tree branching and
        rejection filtering). Default: the observation itself when it is an integer
        scalar."""
        obs = jnp.asarray(observation)
        if obs.ndim != 0 or not jnp.issubdtype(obs.dtype, jnp.integer):
            raise NotImplementedError(
                f"{type(self).__name__}.obs_key: observations of shape {obs.shape} and "
                f"dtype {obs.dtype} need an explicit obs_key(observation) -> int32"
            )
        return obs.astype(jnp.int32)

    def transition_log_prob(self, next_state: State, state: State, action: Action) -> jax.Array:
        raise NotImplementedError(
            f"{type(self).__name__} has no explicit transition_log_prob; use a "
            "sampling-based belief (Particles) or define it"
        )

    def obs_log_prob(self, observation: Observation, next_state: State, action: Action) -> jax.Array:
        raise NotImplementedError(
            f"{type(self).__name__} has no explicit obs_log_prob; use Particles "
            "(rejection by obs_key) or define it"
        )

    def init_log_prob(self, state: State) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} has no explicit init_log_prob")

    def enumerate_states(self) -> State:
        raise NotImplementedError(f"{type(self).__name__} cannot enumerate its states")

    def as_tabular(self):
        raise NotImplementedError(f"{type(self).__name__} has no tabular export")

    # ----- derived ------------------------------------------------------------
    def step(self, key: PRNGKey, state: State, action: Action) -> Step:
        """The blackbox G: ``(s', o, r, done) ~ G(s, a)`` from T, O and R (the key
        split in two by :func:`pomdpjax.sampling.split_pair`)."""
        check_action(action, self.num_actions)
        k_t, k_o = sampling.split_pair(key)
        next_state = self.transition(k_t, state, action)
        obs = self.observe(k_o, next_state, action)
        r = jnp.asarray(self.reward(state, action, next_state), jnp.float32)
        return Step(next_state, obs, r, jnp.asarray(self.is_terminal(next_state)))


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
      num_obs: optional static number of observations when they are ``0..num_obs-1``.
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
        from pomdpjax.models.tabular import tabulate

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

    def init_state(self, key):
        return self.init_fn(self.params, key)

    def step(self, key, state, action):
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
