"""A gymnax-style RL interface to pomdpjax models (``pomdpjax.rl``).

``pomdpjax.Environment`` is a model together with its true state (the paper's
environment); :class:`GymEnv` is the pure, gymnax-style interface an RL training
loop calls: ``reset(key, params) -> (obs, state)`` and ``step(key, state, action,
params) -> (obs, state, reward, terminated, truncated, info)``, with the model
pytree as ``params``. See docs/rl.md.
"""
from pomdpjax.rl import spaces
from pomdpjax.rl.env import EnvState, GymEnv, base_state, make
from pomdpjax.rl.features import belief_features
from pomdpjax.rl.wrappers import (AutoReset, BeliefObservation, BeliefState, FlattenObservation,
                                  PrevActionObservation, TimeLimit, Wrapper)

__all__ = ["GymEnv", "EnvState", "make", "spaces", "base_state", "Wrapper", "FlattenObservation",
           "PrevActionObservation", "TimeLimit", "AutoReset", "BeliefObservation", "BeliefState",
           "belief_features"]
