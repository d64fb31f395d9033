"""POMCP (Silver & Veness 2010): PO-UCT over a particle belief, whose depth-one
nodes keep reservoirs of the states that simulations carried into them, so that
after the real action and observation the next belief is that node's particles.

Belief: a :class:`pomdpjax.beliefs.Particles` of ``N`` particles; every depth-one
(action, observation) node holds a reservoir of ``R = N`` states (reservoir
sampling, so a node visited more than ``N`` times keeps a uniform sample of its
states). ``update(key, model, belief, state, action, observation)``:

* the matching depth-one node has ``m >= 1`` states: the new belief holds them,
  and when ``m < N`` the ``N - m`` missing slots are copies of the kept states
  passed through the belief's ``reinvigorate(key, state, action, observation)``
  function when it has one (POMCP's domain-specific reinvigoration). The count
  ``N - m`` is reported in the new belief's ``num_invented``;
* the observation never appeared in the tree (or no state reached the node): the
  belief's own rejection update (``Particles.update``) is used instead, with its
  own ``num_invented``.

By default each step searches a fresh tree: the statistic that matters most
across steps, the belief, is carried by the reservoir. ``reuse_tree=True`` keeps
the subtree under the real action and observation as well (Silver & Veness's and
pomdp-py's behaviour): :func:`pomdpjax.solvers.tree.reroot` compacts it to the
front of the fixed-capacity arrays, and the next ``plan`` adds ``num_sims``
simulations to it. The planner state holds the root's observation table and the
reservoirs (fixed shapes), which is what ``update`` needs, and the kept tree.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.beliefs.particles import Particles
from pomdpjax.policies import Planner
from pomdpjax import pytree
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.solvers.tree import (KeptTree, TreeSearchConfig, best_action, check_tree_model,
                                   init_tree, obs_width, root_info, run_simulations, search_key,
                                   search_with_time_limit)

__all__ = ["pomcp", "pomcp_from_config", "PomcpState", "reservoir_belief", "pomcp_plan_for_time"]


@pytree_dataclass
class PomcpState:
    """POMCP's planner state: what ``update`` needs from the last search.

    Attributes:
      obs_keys: int32[A, K], the root's observation keys per action.
      used: bool[A, K], which of those slots hold a child.
      reservoir: pytree of states with leading axes ``[A, K, N]``.
      count: int32[A, K], states offered to each reservoir (kept: ``min(count, N)``).
      kept: ``()``; with ``reuse_tree``, the :class:`~pomdpjax.solvers.tree.KeptTree`
        for the next step.
    """

    obs_keys: jax.Array
    used: jax.Array
    reservoir: Any
    count: jax.Array
    kept: Any = ()


def _check_belief(belief: Any) -> None:
    if not isinstance(belief, Particles):
        raise TypeError(
            f"POMCP needs a pomdpjax.beliefs.Particles belief (its next belief is the "
            f"particles of a tree node), got {type(belief).__name__}; use PO-UCT "
            f"(pomdpjax.solvers.pouct.pouct) to plan from any belief")


def _config(cfg: TreeSearchConfig, belief: Particles) -> TreeSearchConfig:
    import dataclasses

    return dataclasses.replace(cfg, reservoir_size=belief.num_particles)


def reservoir_belief(key: jax.Array, model: Any, belief: Particles, state: PomcpState,
                     action: jax.Array, observation: Any) -> Particles:
    """The next belief from the depth-one reservoirs (see the module docstring)."""
    n = belief.num_particles
    action = jnp.asarray(action, jnp.int32)
    okey = jnp.asarray(model.obs_key(observation), jnp.int32)
    match = state.used[action] & (state.obs_keys[action] == okey)
    found = match.any()
    slot = jnp.argmax(match)
    m = jnp.where(found, jnp.minimum(state.count[action, slot], n), 0).astype(jnp.int32)
    k_fill, k_inv, k_rej = jax.random.split(key, 3)
    kept = jax.tree_util.tree_map(lambda r: r[action, slot], state.reservoir)   # [N, ...]
    src = jax.random.randint(k_fill, (n,), 0, jnp.maximum(m, 1))
    fill = jax.tree_util.tree_map(lambda x: x[src], kept)
    if belief.reinvigorate is not None:
        fill = jax.vmap(belief.reinvigorate, in_axes=(0, 0, None, None))(
            jax.random.split(k_inv, n), fill, action, observation)
    keep = jnp.arange(n) < m

    def pick(k, f):
        mask = keep.reshape((n,) + (1,) * (k.ndim - 1))
        return jnp.where(mask, k, f)

    states = jax.tree_util.tree_map(pick, kept, fill)
    from_tree = Particles(states, (n - m).astype(jnp.int32), belief.max_rounds, belief.reinvigorate)
    return jax.lax.cond(m > 0, lambda: from_tree,
                        lambda: belief.update(k_rej, model, action, observation))


def pomcp_from_config(cfg: TreeSearchConfig, name: str = "pomcp") -> Planner:
    """A POMCP :class:`Planner` from a :class:`TreeSearchConfig` (its
    ``reservoir_size`` is set to the belief's particle count)."""

    def init(key, model, belief):
        check_tree_model(model, "POMCP")
        _check_belief(belief)
        a, k = int(model.num_actions), obs_width(cfg, model)
        n = belief.num_particles
        res = jax.tree_util.tree_map(lambda x: jnp.zeros((a, k) + x.shape, x.dtype), belief.states)
        del n
        kept = ()
        if cfg.reuse_tree:
            s0 = belief.sample(key)
            kept = KeptTree.of(init_tree(_config(cfg, belief), model, s0, s0), False)
        return PomcpState(jnp.zeros((a, k), jnp.int32), jnp.zeros((a, k), bool), res,
                          jnp.zeros((a, k), jnp.int32), kept)

    def plan(key, model, belief, state):
        check_tree_model(model, "POMCP")
        _check_belief(belief)
        c = _config(cfg, belief)
        k_init, k_sims = jax.random.split(search_key(key))
        s0 = belief.sample(k_init)
        tree = init_tree(c, model, s0, s0)
        if cfg.reuse_tree:
            tree = state.kept.resume(tree)
        tree = run_simulations(c, model, tree, k_sims, belief.sample, 0, c.num_sims)
        kept = KeptTree.of(tree) if cfg.reuse_tree else ()
        new_state = PomcpState(tree.obs_keys[0], tree.children[0] >= 0, tree.reservoir,
                               tree.reservoir_count, kept)
        return best_action(tree), new_state, root_info(tree)

    def update(key, model, belief, state, action, observation):
        _check_belief(belief)
        new_belief = reservoir_belief(key, model, belief, state, action, observation)
        if cfg.reuse_tree:
            state = pytree.replace(state, kept=KeptTree.subtree(
                cfg, state.kept.tree, action, model.obs_key(observation)))
        return new_belief, state

    return Planner(init, plan, update, name)


def pomcp(num_sims: int = 1000, max_depth: int = 20, discount: float | None = None,
          exploration_const: float = math.sqrt(2.0), num_visits_init: int = 0,
          value_init: float = 0.0, rollout_policy=None, action_prior=None,
          max_obs: int | None = None, max_nodes: int | None = None,
          reuse_tree: bool = False) -> Planner:
    """POMCP planner (settings as :class:`pomdpjax.solvers.tree.TreeSearchConfig`)."""
    cfg = TreeSearchConfig(num_sims=num_sims, max_depth=max_depth, discount=discount,
                           exploration_const=exploration_const, num_visits_init=num_visits_init,
                           value_init=value_init, rollout_policy=rollout_policy,
                           action_prior=action_prior, max_obs=max_obs, max_nodes=max_nodes,
                           reuse_tree=reuse_tree)
    return pomcp_from_config(cfg)


def pomcp_plan_for_time(key: jax.Array, model: Any, belief: Particles, time_limit_s: float,
                        chunk_sims: int = 256, max_sims: int = 1_000_000, **settings) -> tuple:
    """Plan one step by wall-clock budget (host side); see
    :func:`pomdpjax.solvers.tree.search_with_time_limit`. Returns ``(action, info)``
    (the tree in ``info["tree"]`` carries the reservoirs)."""
    check_tree_model(model, "POMCP")
    _check_belief(belief)
    cfg = TreeSearchConfig(num_sims=max_sims, reservoir_size=belief.num_particles, **settings)
    return search_with_time_limit(cfg, key, model, belief, time_limit_s, chunk_sims, reservoir=True)


def _factory(model, settings):
    from pomdpjax.solvers.pouct import settings_to_config

    return pomcp_from_config(settings_to_config(model, settings))


def _register() -> None:
    from pomdpjax.solvers.registry import register_solver

    register_solver("pomcp", _factory)


_register()
