"""The paper's Agent, Environment and Problem, as immutable pytrees.

The agent plans and updates its belief with *its* model; the environment evolves
with *its* model. They may differ (a learned, simplified or mis-specified agent
model), exactly as in pomdp-py.
"""
from __future__ import annotations

from typing import Any

import jax

from pomdpjax.models.protocol import POMDP, Step, check_model_action
from pomdpjax.models.specs import check_compatible
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["Agent", "Environment", "Problem"]


@pytree_dataclass
class Environment:
    """The world: a model and its (hidden) true state."""

    model: POMDP
    state: Any

    @classmethod
    def create(cls, key: jax.Array, model: POMDP) -> "Environment":
        return cls(model, model.init_state(key))

    def step(self, key: jax.Array, action: Any) -> tuple["Environment", Step]:
        """Apply ``action``: returns the new environment and ``Step(s', o, r, done)``.
        A concrete action is checked against the model's action spec."""
        check_model_action(self.model, action)
        out = self.model.step(key, self.state, action)
        return Environment(self.model, out.next_state), out


@pytree_dataclass
class Agent:
    """The decision maker: its own model, its belief, a planner and its state.

    ``planner`` is a :class:`pomdpjax.policies.Planner` (static: a bundle of pure
    functions); ``planner_state`` is whatever its ``init`` returned.
    """

    model: POMDP
    belief: Any
    planner_state: Any
    planner: Any = static_field()

    @classmethod
    def create(cls, key: jax.Array, model: POMDP, belief: Any, planner: Any) -> "Agent":
        return cls(model, belief, planner.init(key, model, belief), planner)

    def plan(self, key: jax.Array) -> tuple[Any, "Agent", Any]:
        """Choose an action: returns ``(action, agent, info)``."""
        action, ps, info = self.planner.plan(key, self.model, self.belief, self.planner_state)
        return action, Agent(self.model, self.belief, ps, self.planner), info

    def update(self, key: jax.Array, action: Any, observation: Any) -> "Agent":
        """Update belief and planner state after acting and observing."""
        belief, ps = self.planner.update(key, self.model, self.belief, self.planner_state,
                                         action, observation)
        return Agent(self.model, belief, ps, self.planner)


@pytree_dataclass
class Problem:
    """An agent paired with an environment. :meth:`create` checks that their
    models agree on the action and observation specs."""

    agent: Agent
    env: Environment

    @classmethod
    def create(cls, agent: Agent, env: Environment) -> "Problem":
        """``Problem(agent, env)`` after
        :func:`~pomdpjax.models.specs.check_compatible` of the two models.

        Raises:
          ValueError: the agent's model has another action count or action space,
            or reads observations of another structure, than the environment's.
        """
        check_compatible(env.model, agent.model)
        return cls(agent, env)
