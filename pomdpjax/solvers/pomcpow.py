"""POMCPOW (Sunberg & Kochenderfer, ICAPS 2018): tree search with progressive
widening on actions and observations, whose observation nodes hold weighted
particle collections, for continuous (or very large) observation spaces.

One simulation descends from a root state drawn from the belief. At a node it
widens the actions (:func:`~pomdpjax.solvers.widening.widen_action`), picks one
by UCB1 and steps the model, ``(s', o, r) ~ G(s, a)``. Then, with ``n`` the
action's visits and ``c`` its children:

* ``c <= k_observation n^alpha_observation`` (observation widening): ``o`` joins
  the child whose observation equals it (``match_obs``), the simulation going on
  with ``(s', r)``, the generated state (a draw given ``o``); or it makes a new
  child holding ``o`` and the particle ``s'``, and the simulation ends with a
  rollout from ``s'``. Either way the child's generation count grows by one;
* otherwise an existing child is drawn in proportion to how often it was
  generated, ``s'`` joins its particle collection with log weight
  ``log Z(o_child | s, a, s') = model.obs_log_prob(o_child, s', a)``, and the
  simulation goes on from a particle (state and reward) drawn from the collection
  in proportion to the weights.

A terminal ``s'`` ends the simulation (no node, no particle), as does the
``max_depth``-th step. Returns are backed up as in PO-UCT (running means).

Fixed capacity: ``num_sims + 1`` nodes (one new node per simulation at most);
each node keeps at most ``num_particles`` weighted particles: past that, reservoir
sampling keeps a uniform sample of the (state, reward, weight) triples offered,
so the collection stays an unbiased weighted sample of them. A widening that
finds no free observation slot (``max_obs``) or no free node draws an existing
child instead and is counted in ``obs_overflow`` / ``node_overflow``.

Example::

    import jax, pomdpjax as pj
    from pomdpjax.solvers.pomcpow import pomcpow
    model = pj.make("lightdark")
    planner = pomcpow(num_sims=1000, max_depth=20, exploration_const=90.0,
                      k_observation=5.0, alpha_observation=1 / 15)
    action, _, info = jax.jit(lambda k, b: planner.plan(k, model, b, ()))(
        jax.random.key(0), pj.make_belief("lightdark", model) if False else
        planner_belief)   # any belief with sample(key)
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.policies import Planner, belief_update
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.solvers.tree import search_key
from pomdpjax.solvers.widening import (WideningConfig, WideningTree, backup, best_slot,
                                       check_widening_model, draw_log_weighted,
                                       init_widening_tree, new_node, rollout_any, widen_action,
                                       widen_limit, widening_info, select_slot)

__all__ = ["pomcpow", "pomcpow_from_config", "PomcpowNodes", "empty_nodes", "simulate",
           "run_simulations", "search"]


@pytree_dataclass
class PomcpowNodes:
    """POMCPOW's per-node data (the tree's ``extra``), ``N`` nodes of ``P`` particles.

    Attributes:
      obs: pytree of observations, leading axis ``N`` (node 0's is unused).
      states: pytree of states, leading axes ``[N, P]``.
      rewards: float32[N, P], the reward of the step that generated each particle.
      log_w: float32[N, P], each particle's log weight.
      count: int32[N], particles offered to each node (kept: ``min(count, P)``).
    """

    obs: Any
    states: Any
    rewards: jax.Array
    log_w: jax.Array
    count: jax.Array


def _probe(model: Any, state: Any, action: Any) -> Any:
    return jax.eval_shape(lambda k: model.step(k, state, action).observation, jax.random.key(0))


def empty_nodes(cfg: WideningConfig, model: Any, state: Any, action: Any) -> PomcpowNodes:
    """Empty per-node data for ``cfg.capacity`` nodes, shaped like ``state`` and
    the observation ``model.step`` emits."""
    n, p = cfg.capacity, int(cfg.num_particles)
    obs = jax.tree_util.tree_map(lambda x: jnp.zeros((n,) + x.shape, x.dtype),
                                 _probe(model, state, action))
    states = jax.tree_util.tree_map(
        lambda x: jnp.zeros((n, p) + jnp.shape(x), jnp.asarray(x).dtype), state)
    return PomcpowNodes(obs, states, jnp.zeros((n, p), jnp.float32),
                        jnp.full((n, p), -jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))


def _take(tree: Any, i: jax.Array) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _offer(nodes: PomcpowNodes, key: jax.Array, node: jax.Array, state: Any, reward: jax.Array,
           log_w: jax.Array, do: jax.Array) -> PomcpowNodes:
    """Offer one particle to ``node``'s collection (reservoir sampling) when ``do``."""
    n_cap, p = nodes.rewards.shape
    cnt = nodes.count[node]
    j = jnp.where(cnt < p, cnt, jax.random.randint(key, (), 0, jnp.maximum(cnt + 1, 1)))
    i = jnp.where(do & (j < p), node, n_cap)
    return PomcpowNodes(
        nodes.obs,
        jax.tree_util.tree_map(lambda b, x: b.at[i, j].set(x, mode="drop"), nodes.states, state),
        nodes.rewards.at[i, j].set(reward, mode="drop"), nodes.log_w.at[i, j].set(log_w, mode="drop"),
        nodes.count.at[jnp.where(do, node, n_cap)].add(1, mode="drop"))


def _obs_equal(stored: Any, obs: Any) -> jax.Array:
    """bool[K]: which of the stored observations (leading axis K) equal ``obs``."""
    eqs = jax.tree_util.tree_map(
        lambda s, o: jnp.all((s == o).reshape(s.shape[0], -1), axis=-1), stored, obs)
    return jnp.all(jnp.stack(jax.tree_util.tree_leaves(eqs)), axis=0)


def _observe_step(cfg, model, tree, keys, node, slot, action, out, d):
    """The observation part of one tree step (see the module docstring). Returns
    ``(tree, go_on, leaf, next_node, state, reward)``."""
    k_off, k_draw, k_res = keys
    nodes: PomcpowNodes = tree.extra
    n_cap, k_cap = tree.capacity, tree.children.shape[-1]
    kids, cnt = tree.children[node, slot], tree.counts[node, slot]
    used = kids >= 0
    nch = used.sum().astype(jnp.int32)
    n_ha = jnp.maximum(tree.stats[node, slot, 0], 0.0)
    widen = nch.astype(jnp.float32) <= widen_limit(cfg.k_observation, cfg.alpha_observation, n_ha)
    sp, o, r, done = out.next_state, out.observation, jnp.asarray(out.reward, jnp.float32), \
        jnp.asarray(out.done, bool)
    branch = (~done) & (d + 1 < cfg.max_depth)
    if cfg.match_obs:
        match = used & _obs_equal(_take(nodes.obs, jnp.maximum(kids, 0)), o)
    else:
        match = jnp.zeros_like(used)
    found = match.any()
    has_free, room = nch < k_cap, tree.num_nodes < n_cap
    is_match = branch & widen & found
    is_new = branch & widen & ~found & has_free & room
    is_draw = branch & ~is_match & ~is_new & (nch > 0)
    is_leaf = branch & ~is_match & ~is_new & (nch == 0)
    # the child: the matching one, a new one, or one drawn in proportion to counts
    j_draw = draw_log_weighted(jax.random.uniform(k_draw), jnp.log(cnt.astype(jnp.float32)), used)
    j = jnp.where(is_match, jnp.argmax(match), jnp.where(is_new, nch, j_draw)).astype(jnp.int32)
    tree, made = new_node(cfg, model, tree, sp, node, slot, j, d + 1, is_new)
    nodes = tree.extra
    nodes = dataclasses.replace(nodes, obs=jax.tree_util.tree_map(
        lambda b, x: b.at[made].set(x, mode="drop"), nodes.obs, o))
    child = jnp.where(is_new, made, kids[j])
    tree = dataclasses.replace(tree, counts=tree.counts.at[
        jnp.where(is_match, node, n_cap), slot, j].add(1, mode="drop"))
    o_child = _take(nodes.obs, jnp.clip(child, 0, n_cap - 1))
    log_z = jnp.asarray(model.obs_log_prob(o_child, sp, action), jnp.float32)
    nodes = _offer(nodes, k_off, jnp.clip(child, 0, n_cap - 1), sp, r, log_z,
                   is_match | is_new | is_draw)
    # the draw branch goes on from a particle of the child's collection
    c_safe = jnp.clip(child, 0, n_cap - 1)
    valid = jnp.arange(nodes.rewards.shape[1]) < nodes.count[c_safe]
    i = draw_log_weighted(jax.random.uniform(k_res), nodes.log_w[c_safe], valid)
    s_draw = _take(_take(nodes.states, c_safe), i)
    state = jax.tree_util.tree_map(lambda a, b: jnp.where(is_draw, a, b), s_draw, sp)
    reward = jnp.where(is_draw, nodes.rewards[c_safe, i], r)
    tree = dataclasses.replace(
        tree, extra=nodes,
        obs_overflow=tree.obs_overflow + (branch & widen & ~found & ~has_free).astype(jnp.int32),
        node_overflow=tree.node_overflow + (branch & widen & ~found & has_free & ~room).astype(
            jnp.int32))
    return tree, is_match | is_draw, is_new | is_leaf, child, state, reward, done


def simulate(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array,
             root_state: Any) -> WideningTree:
    """One POMCPOW simulation from ``root_state`` (one ``lax.while_loop`` of tree
    steps, then a rollout from a new node's particle, then the backup)."""
    depth, gamma = int(cfg.max_depth), cfg.gamma(model)
    k_loop, k_leaf = jax.random.split(key)
    c0 = dict(key=k_loop, tree=tree, node=jnp.zeros((), jnp.int32), state=root_state,
              depth=jnp.zeros((), jnp.int32), in_tree=jnp.asarray(True),
              stop=jnp.asarray(model.is_terminal(root_state), bool),
              path=jnp.zeros((depth, 2), jnp.int32), rewards=jnp.zeros((depth,), jnp.float32))

    def cond(c):
        return c["in_tree"] & (~c["stop"]) & (c["depth"] < depth)

    def body(c):
        k, k_act, k_sel, k_step, k_off, k_draw, k_res = jax.random.split(c["key"], 7)
        node, d = c["node"], c["depth"]
        t = widen_action(cfg, model, c["tree"], k_act, node, c["state"])
        slot = select_slot(jax.random.uniform(k_sel), t.stats[node], cfg.exploration_const)
        a = t.actions[node, slot]
        out = model.step(k_step, c["state"], a)
        t, go_on, leaf, child, state, reward, done = _observe_step(
            cfg, model, t, (k_off, k_draw, k_res), node, slot, a, out, d)
        at = jnp.arange(depth) == d
        return dict(key=k, tree=t, node=jnp.where(go_on, child, node), state=state, depth=d + 1,
                    in_tree=go_on, stop=done,
                    path=jnp.where(at[:, None], jnp.stack([node, slot]), c["path"]),
                    rewards=jnp.where(at, reward, c["rewards"]))

    c = jax.lax.while_loop(cond, body, c0)
    steps_left = jnp.where(c["stop"], 0, depth - c["depth"])
    value = jnp.where(steps_left > 0, rollout_any(k_leaf, model, c["state"], steps_left, gamma,
                                                  cfg.rollout_policy), 0.0)
    return backup(c["tree"], c["path"], c["rewards"], c["depth"], value, gamma)


def run_simulations(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array,
                    sample_root: Any, start: Any, count: int) -> WideningTree:
    """Simulations ``start .. start+count-1``; simulation ``i`` uses
    ``fold_in(key, i)`` (its root state ``sample_root(k)`` from half of it), so
    the tree depends only on which simulations ran."""

    def body(i, t):
        k_root, k_sim = jax.random.split(jax.random.fold_in(key, i))
        return simulate(cfg, model, t, k_sim, sample_root(k_root))

    start = jnp.asarray(start, jnp.int32)
    return jax.lax.fori_loop(start, start + int(count), body, tree)


def start_tree(cfg: WideningConfig, model: Any, belief: Any, key: jax.Array) -> tuple:
    """``(tree, sims_key)``: the empty tree of a search from ``belief``."""
    k_init, k_sims = jax.random.split(search_key(key))
    s0 = belief.sample(k_init)
    a0 = init_widening_tree(cfg, model, s0).actions[0, 0]
    return init_widening_tree(cfg, model, s0, empty_nodes(cfg, model, s0, a0)), k_sims


def search(cfg: WideningConfig, model: Any, belief: Any, key: jax.Array) -> WideningTree:
    """The tree of ``cfg.num_sims`` simulations from ``belief`` (any belief with
    ``sample(key)``)."""
    tree, k_sims = start_tree(cfg, model, belief, key)
    return run_simulations(cfg, model, tree, k_sims, belief.sample, 0, cfg.num_sims)


def _check(model: Any, belief: Any, cfg: WideningConfig) -> None:
    check_widening_model(model, cfg, "POMCPOW")
    if not callable(getattr(belief, "sample", None)):
        raise TypeError(f"POMCPOW needs a belief with sample(key) -> state, got "
                        f"{type(belief).__name__}")


def pomcpow_from_config(cfg: WideningConfig, name: str = "pomcpow") -> Planner:
    """A POMCPOW :class:`~pomdpjax.policies.Planner`: ``plan(key, model, belief,
    state) -> (action, state, info)`` searches a fresh tree (info:
    :func:`~pomdpjax.solvers.widening.widening_info`); ``update`` is the
    belief's own; the planner state is ``()``."""

    def init(key, model, belief):
        _check(model, belief, cfg)
        return ()

    def plan(key, model, belief, state):
        _check(model, belief, cfg)
        tree = search(cfg, model, belief, key)
        return tree.actions[0, best_slot(tree)], state, widening_info(tree)

    return Planner(init, plan, belief_update, name)


def pomcpow(num_sims: int = 1000, max_depth: int = 20, **settings: Any) -> Planner:
    """A POMCPOW planner; ``settings``: those of
    :class:`~pomdpjax.solvers.widening.WideningConfig` (``num_particles`` is the
    per-node collection's capacity)."""
    return pomcpow_from_config(WideningConfig(num_sims=num_sims, max_depth=max_depth, **settings))
