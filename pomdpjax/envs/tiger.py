"""Tiger (Kaelbling, Littman & Cassandra 1998), built from the paper's parts.

States: 0 = tiger-left, 1 = tiger-right. Actions: 0 = listen, 1 = open-left,
2 = open-right. Observations: 0 = growl-left, 1 = growl-right.
Listening costs 1 and hears the correct side with probability ``1 - noise``;
opening the tiger's door costs 100, the other door pays 10; opening resets the
problem (tiger placed uniformly) and gives an uninformative observation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from pomdpjax.models.base import (ComposedPOMDP, InitialStateModel, ObservationModel,
                                  PolicyModel, RewardModel, TransitionModel)
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["make_tiger", "TigerTransition", "TigerObservation", "TigerReward",
           "STATES", "ACTIONS", "OBSERVATIONS", "LISTEN", "OPEN_LEFT", "OPEN_RIGHT"]

STATES = ("tiger-left", "tiger-right")
ACTIONS = ("listen", "open-left", "open-right")
OBSERVATIONS = ("growl-left", "growl-right")
LISTEN, OPEN_LEFT, OPEN_RIGHT = 0, 1, 2
_LOG_HALF = -0.6931471805599453


@pytree_dataclass
class TigerInitial(InitialStateModel):
    """Tiger behind either door with probability 1/2."""

    def sample(self, key):
        return jax.random.bernoulli(key).astype(jnp.int32)

    def log_prob(self, state):
        return jnp.full((), _LOG_HALF, jnp.float32)


@pytree_dataclass
class TigerTransition(TransitionModel):
    """Listening keeps the state; opening a door resets it uniformly."""

    def sample(self, key, state, action):
        reset = jax.random.bernoulli(key).astype(jnp.int32)
        return jnp.where(action == LISTEN, state, reset).astype(jnp.int32)

    def log_prob(self, next_state, state, action):
        stay = jnp.where(next_state == state, 0.0, -jnp.inf)
        return jnp.where(action == LISTEN, stay, _LOG_HALF).astype(jnp.float32)


@pytree_dataclass
class TigerObservation(ObservationModel):
    """Listening hears the tiger's side w.p. ``1 - noise``; opening hears noise."""

    noise: jax.Array

    def sample(self, key, next_state, action):
        flip = jax.random.bernoulli(key, self.noise)
        heard = jnp.where(flip, 1 - next_state, next_state)
        coin = jax.random.bernoulli(key).astype(jnp.int32)
        return jnp.where(action == LISTEN, heard, coin).astype(jnp.int32)

    def log_prob(self, observation, next_state, action):
        p = jnp.where(observation == next_state, 1.0 - self.noise, self.noise)
        return jnp.where(action == LISTEN, jnp.log(p), _LOG_HALF).astype(jnp.float32)


@pytree_dataclass
class TigerReward(RewardModel):
    """-1 to listen, +10 for the tiger-free door, -100 for the tiger's door."""

    listen_cost: jax.Array
    treasure: jax.Array
    penalty: jax.Array

    def __call__(self, state, action, next_state):
        opened = action - 1  # 0 = left, 1 = right
        r_open = jnp.where(opened == state, -self.penalty, self.treasure)
        return jnp.where(action == LISTEN, -self.listen_cost, r_open).astype(jnp.float32)


@pytree_dataclass
class TigerPolicy(PolicyModel):
    num_actions: int = static_field(default=3)


def make_tiger(noise: float = 0.15, discount: float = 0.95, listen_cost: float = 1.0,
               treasure: float = 10.0, penalty: float = 100.0) -> ComposedPOMDP:
    """The Tiger problem as a :class:`ComposedPOMDP` of its parts.

    Args:
      noise: probability that listening hears the wrong side, in [0, 0.5].
      discount: γ. listen_cost, treasure, penalty: reward magnitudes.
    """
    if not 0.0 <= noise <= 0.5:
        raise ValueError(f"noise must be in [0, 0.5], got {noise}")
    f = lambda v: jnp.asarray(v, jnp.float32)
    return ComposedPOMDP(
        initial=TigerInitial(),
        transition_model=TigerTransition(),
        observation_model=TigerObservation(f(noise)),
        reward_model=TigerReward(f(listen_cost), f(treasure), f(penalty)),
        policy_model=TigerPolicy(),
        num_actions=3,
        discount=float(discount),
        states=jnp.arange(2, dtype=jnp.int32),
        num_obs=2,
    )
