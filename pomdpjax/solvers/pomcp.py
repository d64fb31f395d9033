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
from pomdpjax.solvers.timed import TimedPlanner, TimedSearch, cached_planner
from pomdpjax.solvers.tree import (keys_equal, KeptTree, LeafEvaluation, SelectionRule, StepHook,
                                   TreeSearchConfig, TreeStep, best_action, check_tree_model,
                                   init_tree, obs_key_width, obs_width, root_info, run_simulations,
                                   search_key)

__all__ = ["pomcp", "pomcp_from_config", "PomcpState", "Reservoirs", "RESERVOIR_HOOK",
           "empty_reservoirs", "reservoir_belief", "pomcp_plan_for_time", "pomcp_for_time",
           "pomcp_timed_from_config"]


@pytree_dataclass
class Reservoirs:
    """The depth-one state reservoirs of one search (the tree's ``extra``).

    Attributes:
      states: pytree of states with leading axes ``[A, K, R]``: reservoir
        ``(a, k)`` belongs to the root's child in slot ``k`` of action ``a``.
      count: int32[A, K], states offered to each (kept: ``min(count, R)``).
    """

    states: Any
    count: jax.Array


def empty_reservoirs(cfg: TreeSearchConfig, model: Any, state: Any, size: int) -> Reservoirs:
    """Empty reservoirs of ``size`` states each, shaped like ``state``, one per
    slot of the root's observation tables."""
    a, k = int(model.num_actions), obs_width(cfg, model)
    states = jax.tree_util.tree_map(
        lambda x: jnp.zeros((a, k, int(size)) + jnp.shape(x), jnp.asarray(x).dtype), state)
    return Reservoirs(states, jnp.zeros((a, k), jnp.int32))


def _where_tree(c, x, y):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), x, y)


def _hook_init(root_state):
    z = jnp.zeros((), jnp.int32)
    return (jnp.asarray(False), z, z, root_state)


def _hook_step(carry, s: TreeStep):
    """Record the first step: its (action, slot, next state), and whether that
    state reached a depth-one node (an existing child or the new one)."""
    reached, action, slot, state = carry
    first = s.depth == 0
    return (reached | (first & (s.found | s.alloc)), jnp.where(first, s.action, action),
            jnp.where(first, s.slot, slot), _where_tree(first, s.next_state, state))


def _hook_finish(key, res: Reservoirs, carry) -> Reservoirs:
    """Offer the depth-one state to its node's reservoir (reservoir sampling: the
    ``c``-th state offered replaces a uniform slot with probability ``R / c``)."""
    reached, ra, rs, state = carry
    n_act = res.count.shape[0]
    r = jax.tree_util.tree_leaves(res.states)[0].shape[2]
    cnt = res.count[ra, rs]
    j = jnp.where(cnt < r, cnt, jax.random.randint(key, (), 0, jnp.maximum(cnt + 1, 1)))
    ja = jnp.where(reached & (j < r), ra, n_act)
    states = jax.tree_util.tree_map(
        lambda buf, x: buf.at[ja, rs, j].set(x, mode="drop"), res.states, state)
    return Reservoirs(states, res.count.at[ra, rs].add(reached.astype(jnp.int32)))


#: POMCP's per-step extra for :func:`pomdpjax.solvers.tree.simulate`: the state
#: each simulation carries to depth one goes to that node's reservoir.
RESERVOIR_HOOK = StepHook(_hook_init, _hook_step, _hook_finish)


@pytree_dataclass
class PomcpState:
    """POMCP's planner state: what ``update`` needs from the last search.

    Attributes:
      obs_keys: int32[A, K] (int32[A, K, W] for vector keys), the root's
        observation keys per action.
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


def reservoir_belief(key: jax.Array, model: Any, belief: Particles, state: PomcpState,
                     action: jax.Array, observation: Any) -> Particles:
    """The next belief from the depth-one reservoirs (see the module docstring)."""
    n = belief.num_particles
    action = jnp.asarray(action, jnp.int32)
    stored = state.obs_keys[action]                       # [K] or [K, W]
    match = state.used[action] & keys_equal(stored.reshape(stored.shape[0], -1),
                                            model.obs_key(observation))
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


def pomcp_from_config(cfg: TreeSearchConfig, name: str = "pomcp", *,
                      select: SelectionRule | None = None,
                      leaf: LeafEvaluation | None = None) -> Planner:
    """A POMCP :class:`Planner` from a :class:`TreeSearchConfig` (the reservoirs
    hold as many states as the belief has particles; ``select`` and ``leaf`` as
    :func:`pomdpjax.solvers.pouct.pouct_from_config`)."""

    def init(key, model, belief):
        check_tree_model(model, "POMCP")
        _check_belief(belief)
        a, k, w = int(model.num_actions), obs_width(cfg, model), obs_key_width(model)
        res = jax.tree_util.tree_map(lambda x: jnp.zeros((a, k) + x.shape, x.dtype), belief.states)
        kept = ()
        if cfg.reuse_tree:
            kept = KeptTree.of(init_tree(cfg, model, belief.sample(key)), False)
        keys = jnp.zeros((a, k) if w == 1 else (a, k, w), jnp.int32)   # as the tree's obs_keys[0]
        return PomcpState(keys, jnp.zeros((a, k), bool), res,
                          jnp.zeros((a, k), jnp.int32), kept)

    def plan(key, model, belief, state):
        check_tree_model(model, "POMCP")
        _check_belief(belief)
        k_init, k_sims = jax.random.split(search_key(key))
        s0 = belief.sample(k_init)
        tree = init_tree(cfg, model, s0, empty_reservoirs(cfg, model, s0, belief.num_particles))
        if cfg.reuse_tree:
            tree = state.kept.resume(tree)
        tree = run_simulations(cfg, model, tree, k_sims, belief.sample, 0, cfg.num_sims,
                               select, leaf, RESERVOIR_HOOK)
        kept = KeptTree.of(tree) if cfg.reuse_tree else ()
        new_state = PomcpState(tree.obs_keys[0], tree.children[0] >= 0, tree.extra.states,
                               tree.extra.count, kept)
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


def _tree_state(tree, state: PomcpState) -> PomcpState:
    return PomcpState(tree.obs_keys[0], tree.children[0] >= 0, tree.extra.states,
                      tree.extra.count, ())


def _reservoirs_for(cfg, model, belief, root_state) -> Reservoirs:
    return empty_reservoirs(cfg, model, root_state, belief.num_particles)


def pomcp_timed_from_config(cfg: TreeSearchConfig, time_limit_s: float, chunk_sims: int = 256,
                            name: str = "pomcp", *, select: SelectionRule | None = None,
                            leaf: LeafEvaluation | None = None) -> TimedPlanner:
    """A POMCP :class:`~pomdpjax.solvers.timed.TimedPlanner` from a config whose
    ``num_sims`` caps one call's simulations (``reuse_tree`` is not offered: each
    call searches a fresh tree; the reservoirs carry the belief)."""
    if cfg.reuse_tree:
        raise ValueError("planning by time searches a fresh tree per step: reuse_tree=False")
    base = pomcp_from_config(cfg, name)
    search = TimedSearch(cfg, chunk_sims, _reservoirs_for, select, leaf, RESERVOIR_HOOK)
    return TimedPlanner(search, time_limit_s, base.init, _tree_state, base.update, name)


def pomcp_for_time(time_limit_s: float, chunk_sims: int = 256, max_sims: int = 1_000_000,
                   **settings) -> TimedPlanner:
    """POMCP planning ``time_limit_s`` seconds per ``plan`` call, host side, its
    kernels compiled once per (model, belief) structure (as
    :func:`pomdpjax.solvers.pouct.pouct_for_time`); ``plan``'s state feeds
    ``update``'s reservoir belief as :func:`pomcp`'s does."""
    cfg = TreeSearchConfig(num_sims=max_sims, **settings)
    return pomcp_timed_from_config(cfg, time_limit_s, chunk_sims)


def pomcp_plan_for_time(key: jax.Array, model: Any, belief: Particles, time_limit_s: float,
                        chunk_sims: int = 256, max_sims: int = 1_000_000, **settings) -> tuple:
    """Plan one step by wall-clock budget (host side; :func:`pomcp_for_time`,
    compiled once per settings). Returns ``(action, info)`` (``info["tree"]``
    carries the reservoirs in its ``extra``)."""
    check_tree_model(model, "POMCP")
    _check_belief(belief)
    planner = cached_planner(pomcp_for_time, chunk_sims, max_sims, settings)
    action, _, info = planner.plan(key, model, belief, None, time_limit_s)
    return action, info
