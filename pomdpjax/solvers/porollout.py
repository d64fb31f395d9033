"""PO-rollout (the POMCP paper's baseline): every root action scored by its own
Monte-Carlo rollouts.

For each action ``a`` the planner draws ``m = max(1, num_sims // A)`` root states
from the belief, takes ``a``, then follows the rollout policy for ``max_depth - 1``
more steps (stopping at terminal states); ``Q(a)`` is the mean discounted return,
and the legal action with the highest ``Q`` is played. Every (action, rollout)
pair has its own root state and its own random stream, so actions are scored by
independent rollouts (pomdp-py's PORollout scores them all with the same ones, its
issue #80). All ``A * m`` rollouts run as one ``vmap``.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.policies import Planner, belief_update
from pomdpjax.solvers.tree import TreeSearchConfig, rollout, search_key

__all__ = ["porollout"]


def porollout(num_sims: int = 1000, max_depth: int = 20, discount: float | None = None,
              rollout_policy=None) -> Planner:
    """PO-rollout planner.

    Args:
      num_sims: total rollouts per step (> 0), split evenly over the actions.
      max_depth: steps per rollout, the first (scored) action included (> 0).
      discount: γ; ``None`` → the model's.
      rollout_policy: ``(key, state) -> action``; ``None`` → uniform over legal.

    ``info``: ``num_sims`` (int32, rollouts over legal actions), ``tree_full``
    (always ``False``: no tree), ``q_values`` (float32[A], ``-inf`` for illegal
    actions) and ``visit_counts`` (int32[A]).
    """
    cfg = TreeSearchConfig(num_sims=num_sims, max_depth=max_depth, discount=discount,
                           rollout_policy=rollout_policy)

    def init(key, model, belief):
        if not callable(getattr(belief, "sample", None)):
            raise TypeError(f"PO-rollout needs a belief with sample(key), got {type(belief).__name__}")
        return ()

    def plan(key, model, belief, state):
        if not callable(getattr(belief, "sample", None)):
            raise TypeError(f"PO-rollout needs a belief with sample(key), got {type(belief).__name__}")
        a_n = int(model.num_actions)
        m = max(1, int(cfg.num_sims) // a_n)
        gamma = cfg.gamma(model)
        k_legal, k_sims = jax.random.split(search_key(key))
        legal = jnp.asarray(model.legal_actions(belief.sample(k_legal)), bool).reshape((a_n,))

        def one(k, a):
            k_s, k_step, k_roll = jax.random.split(k, 3)
            s = belief.sample(k_s)
            out = model.step(k_step, s, a)
            tail = rollout(k_roll, model, out.next_state, int(cfg.max_depth) - 1, gamma,
                           cfg.rollout_policy)
            g = jnp.asarray(out.reward, jnp.float32) + gamma * jnp.where(out.done, 0.0, tail)
            return jnp.where(model.is_terminal(s), 0.0, g)

        acts = jnp.repeat(jnp.arange(a_n, dtype=jnp.int32), m)
        keys = jax.random.split(k_sims, a_n * m)
        g = jax.vmap(one)(keys, acts).reshape(a_n, m)
        q = jnp.where(legal, g.mean(axis=1), -jnp.inf)
        action = jnp.argmax(q).astype(jnp.int32)
        counts = jnp.where(legal, m, 0).astype(jnp.int32)
        info = {"num_sims": counts.sum().astype(jnp.int32), "tree_full": jnp.asarray(False),
                "q_values": q, "visit_counts": counts}
        return action, state, info

    return Planner(init, plan, belief_update, "porollout")
