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
    from pomdpjax.beliefs.weighted import WeightedParticles
    from pomdpjax.solvers.pomcpow import pomcpow
    model = pj.make("simple-lightdark")
    belief = WeightedParticles.from_model(jax.random.key(0), model, 1000)
    planner = pomcpow(num_sims=1000, max_depth=30, exploration_const=90.0,
                      k_observation=5.0, alpha_observation=1 / 15)
    action, _, info = jax.jit(lambda k: planner.plan(k, model, belief, ()))(jax.random.key(1))
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.policies import Planner
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.solvers.tree import search_key
from pomdpjax.solvers.widening import (TimedWideningPlanner, widening_planner, WideningConfig,
                                       WideningTree, add_node, apply_path,
                                       check_widening_model, draw_log_weighted, empty_path,
                                       init_widening_tree, leaf_estimate, read_node,
                                       seed_root_action,
                                       record_step, select_slot, widen_action, widen_limit)

__all__ = ["pomcpow", "pomcpow_from_config", "pomcpow_timed_from_config", "PomcpowNodes",
           "empty_nodes", "simulate", "run_simulations", "search", "start_tree"]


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


def _obs_equal(stored: Any, obs: Any) -> jax.Array:
    """bool[K]: which of the stored observations (leading axis K) equal ``obs``."""
    eqs = jax.tree_util.tree_map(
        lambda s, o: jnp.all((s == o).reshape(s.shape[0], -1), axis=-1), stored, obs)
    return jnp.all(jnp.stack(jax.tree_util.tree_leaves(eqs)), axis=0)


def _where(c: jax.Array, x: Any, y: Any) -> Any:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), x, y)


def _collection_step(nodes: PomcpowNodes, key: jax.Array, child: jax.Array, sp: Any,
                     r: jax.Array, log_z: jax.Array, offered: jax.Array) -> tuple:
    """The child's collection after offering ``(sp, r, log_z)`` (reservoir
    sampling) when ``offered``, computed from one read of it: ``(states, rewards,
    log_w, count, write_slot, accepted)``."""
    k_slot, _ = jax.random.split(key)
    p = nodes.rewards.shape[1]
    states, rew, lw, cnt = (_take(nodes.states, child), nodes.rewards[child],
                            nodes.log_w[child], nodes.count[child])
    j = jnp.where(cnt < p, cnt, jax.random.randint(k_slot, (), 0, jnp.maximum(cnt + 1, 1)))
    ok = offered & (j < p)
    at = (jnp.arange(p) == j) & ok
    states = jax.tree_util.tree_map(
        lambda b, x: jnp.where(at.reshape((p,) + (1,) * (b.ndim - 1)), x, b), states, sp)
    return (states, jnp.where(at, r, rew), jnp.where(at, log_z, lw),
            cnt + offered.astype(jnp.int32), j, ok)


def _tree_step(cfg: WideningConfig, model: Any, tree: WideningTree, keys: tuple,
               node: jax.Array, state: Any, d: jax.Array) -> dict:
    """One tree step at ``node`` (see the module docstring), reading ``tree`` and
    writing nothing: returns what the step did (``view``, ``slot``, the slot's new
    ``kids`` / ``counts``, the particle offer, the new node, the next ``state``,
    ``reward``, ``go_on``, ``done``)."""
    k_act, k_sel, k_step, k_off, k_draw, k_res = keys
    nodes: PomcpowNodes = tree.extra
    n_cap = tree.capacity
    view = widen_action(cfg, model, read_node(tree, node), k_act, state)
    slot = select_slot(jax.random.uniform(k_sel), view.row, cfg.exploration_const)
    a = view.actions[slot]
    out = model.step(k_step, state, a)
    sp, o, r, done = (out.next_state, out.observation, jnp.asarray(out.reward, jnp.float32),
                      jnp.asarray(out.done, bool))
    kids, cnt = view.children[slot], view.counts[slot]
    used = kids >= 0
    nch = used.sum().astype(jnp.int32)
    n_ha = jnp.maximum(view.row[slot, 0], 0.0)
    widen = nch.astype(jnp.float32) <= widen_limit(cfg.k_observation, cfg.alpha_observation, n_ha)
    branch = (~done) & (d + 1 < cfg.max_depth)
    kid_obs = _take(nodes.obs, jnp.maximum(kids, 0))
    match = used & _obs_equal(kid_obs, o) if cfg.match_obs else jnp.zeros_like(used)
    found = match.any()
    has_free, room = nch < kids.shape[0], tree.num_nodes < n_cap
    is_match = branch & widen & found
    is_new = branch & widen & ~found & has_free & room
    is_draw = branch & ~is_match & ~is_new & (nch > 0)
    j_draw = draw_log_weighted(jax.random.uniform(k_draw), jnp.log(cnt.astype(jnp.float32)), used)
    j = jnp.where(is_match, jnp.argmax(match), jnp.where(is_new, nch, j_draw)).astype(jnp.int32)
    child = jnp.where(is_new, tree.num_nodes, kids[j])
    c_safe = jnp.clip(child, 0, n_cap - 1)
    o_child = _where(is_new | is_match, o, _take(kid_obs, j))
    log_z = jnp.asarray(model.obs_log_prob(o_child, sp, a), jnp.float32)
    offered = is_match | is_new | is_draw
    c_states, c_rew, c_lw, c_cnt, c_slot, accepted = _collection_step(
        nodes, k_off, c_safe, sp, r, log_z, offered)
    i = draw_log_weighted(jax.random.uniform(k_res), c_lw, jnp.arange(c_rew.shape[0]) < c_cnt)
    at_j = jnp.arange(kids.shape[0]) == j
    return dict(
        view=view, slot=slot, child=child, kids=jnp.where(at_j & is_new, child, kids),
        counts=cnt + (at_j & (is_match | is_new)).astype(jnp.int32),
        offer=dict(row=jnp.where(accepted, c_safe, n_cap), slot=c_slot, state=sp, reward=r,
                   log_w=log_z, count_row=jnp.where(offered, c_safe, n_cap), count=c_cnt),
        new=is_new, obs=o, new_state=sp,
        state=_where(is_draw, _take(c_states, i), sp), reward=jnp.where(is_draw, c_rew[i], r),
        go_on=is_match | is_draw, done=done,
        obs_full=branch & widen & ~found & ~has_free,
        node_full=branch & widen & ~found & has_free & ~room)


def _put(buf: Any, at: jax.Array, x: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda b, v: jnp.where(at.reshape((-1,) + (1,) * (b.ndim - 1)), v, b), buf, x)


def _apply_offers(nodes: PomcpowNodes, off: dict, made: jax.Array, obs: Any) -> PomcpowNodes:
    """Write a descent's particle offers (one per step, [D]) and the new node's
    observation."""
    return PomcpowNodes(
        jax.tree_util.tree_map(lambda b, x: b.at[made].set(x, mode="drop"), nodes.obs, obs),
        jax.tree_util.tree_map(lambda b, x: b.at[off["row"], off["slot"]].set(x, mode="drop"),
                               nodes.states, off["state"]),
        nodes.rewards.at[off["row"], off["slot"]].set(off["reward"], mode="drop"),
        nodes.log_w.at[off["row"], off["slot"]].set(off["log_w"], mode="drop"),
        nodes.count.at[off["count_row"]].set(off["count"], mode="drop"))


def simulate(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array,
             root_state: Any) -> WideningTree:
    """One POMCPOW simulation from ``root_state``: a descent (one
    ``lax.while_loop`` that reads the tree), a rollout from a new node's particle,
    then the record written back with the backup."""
    depth, gamma, n_cap = int(cfg.max_depth), cfg.gamma(model), tree.capacity
    k_loop, k_leaf = jax.random.split(key)
    i32 = lambda v: jnp.asarray(v, jnp.int32)                           # noqa: E731
    no = jnp.asarray(False)
    off0 = dict(row=jnp.full((depth,), n_cap, jnp.int32), slot=jnp.zeros((depth,), jnp.int32),
                state=jax.tree_util.tree_map(lambda x: jnp.zeros((depth,) + jnp.shape(x),
                                                                 jnp.asarray(x).dtype), root_state),
                reward=jnp.zeros((depth,), jnp.float32), log_w=jnp.zeros((depth,), jnp.float32),
                count_row=jnp.full((depth,), n_cap, jnp.int32),
                count=jnp.zeros((depth,), jnp.int32))
    obs0 = _take(tree.extra.obs, 0)
    c0 = dict(key=k_loop, node=i32(0), state=root_state, depth=i32(0), in_tree=jnp.asarray(True),
              stop=jnp.asarray(model.is_terminal(root_state), bool), rec=empty_path(tree, depth),
              off=off0, rewards=jnp.zeros((depth,), jnp.float32), new=no, obs=obs0,
              new_state=root_state, new_parent=i32(0), new_slot=i32(0), obs_full=no, node_full=no)

    def cond(c):
        return c["in_tree"] & (~c["stop"]) & (c["depth"] < depth)

    def body(c):
        k, *keys = jax.random.split(c["key"], 7)
        node, d = c["node"], c["depth"]
        st = _tree_step(cfg, model, tree, tuple(keys), node, c["state"], d)
        at = jnp.arange(depth) == d
        return dict(key=k, node=jnp.where(st["go_on"], st["child"], node),
                    state=st["state"], depth=d + 1, in_tree=st["go_on"], stop=st["done"],
                    rec=record_step(c["rec"], d, node, st["slot"], st["view"], st["kids"],
                                    st["counts"]),
                    off=_put(c["off"], at, st["offer"]), rewards=jnp.where(at, st["reward"],
                                                                           c["rewards"]),
                    new=st["new"], obs=_where(st["new"], st["obs"], c["obs"]),
                    new_state=_where(st["new"], st["new_state"], c["new_state"]),
                    new_parent=node, new_slot=st["slot"],
                    obs_full=c["obs_full"] | st["obs_full"],
                    node_full=c["node_full"] | st["node_full"])

    c = jax.lax.while_loop(cond, body, c0)
    steps_left = jnp.where(c["stop"], 0, depth - c["depth"])
    value = leaf_estimate(cfg, k_leaf, model, c["state"], steps_left, gamma)
    tree = apply_path(tree, c["rec"], c["depth"], c["rewards"], value, gamma)
    tree, made = add_node(cfg, model, tree, c["new_state"], c["new_parent"], c["new_slot"],
                          c["depth"], c["new"])
    return dataclasses.replace(
        tree, extra=_apply_offers(tree.extra, c["off"], made, c["obs"]),
        obs_overflow=tree.obs_overflow + c["obs_full"].astype(jnp.int32),
        node_overflow=tree.node_overflow + c["node_full"].astype(jnp.int32))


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
    """``(tree, sims_key)``: the empty tree of a search from ``belief`` (the root's
    first action ``cfg.root_action``'s where set: :func:`seed_root_action`)."""
    k_init, k_sims = jax.random.split(search_key(key))
    s0 = belief.sample(k_init)
    a0 = init_widening_tree(cfg, model, s0).actions[0, 0]
    tree = init_widening_tree(cfg, model, s0, empty_nodes(cfg, model, s0, a0))
    return seed_root_action(cfg, model, tree, jax.random.fold_in(key, 1), belief), k_sims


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

    return widening_planner(cfg, search, _check, name)


def pomcpow(num_sims: int = 1000, max_depth: int = 20, **settings: Any) -> Planner:
    """A POMCPOW planner; ``settings``: those of
    :class:`~pomdpjax.solvers.widening.WideningConfig` (``num_particles`` is the
    per-node collection's capacity)."""
    return pomcpow_from_config(WideningConfig(num_sims=num_sims, max_depth=max_depth, **settings))


def pomcpow_timed_from_config(cfg: WideningConfig, time_limit_s: float, chunk_sims: int = 256,
                       name: str = "pomcpow") -> TimedWideningPlanner:
    """POMCPOW planning ``time_limit_s`` seconds per ``plan`` call, host side
    (:class:`~pomdpjax.solvers.widening.TimedWideningPlanner`; ``cfg.num_sims`` caps a
    call and sizes the tree)."""
    base = pomcpow_from_config(cfg, name)
    return TimedWideningPlanner(cfg, start_tree, run_simulations, time_limit_s, base.init,
                                base.update, chunk_sims, name)
