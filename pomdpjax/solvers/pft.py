"""PFT-DPW (Sunberg & Kochenderfer, ICAPS 2018): a particle-filter tree with
double progressive widening. Every belief node holds ``m`` weighted particles
(``num_particles``); the tree is a tree over beliefs, so the search is that of an
MDP whose states are those particle beliefs.

One simulation descends from the root belief (``m`` states drawn from the
planner's belief, weights equal). At a node it widens the actions
(:func:`~pomdpjax.solvers.widening.widen_action`, the legal actions of the
node's first particle), picks one by UCB1, and with ``n`` the action's visits and
``c`` its children:

* ``c <= k_observation n^alpha_observation``: a new child, by one weighted
  particle-filter step ``G_PF(m)``: one particle drawn by weight gives the
  observation ``o`` (``model.step``); every particle moves (``model.step``, its
  own key) and gains the log weight ``model.obs_log_prob(o, s', a)``; the
  step's reward is the weighted mean of the particles' rewards (a terminal
  particle stays put and earns 0). Weights are normalised; when every weight is
  0 they become uniform; when the effective sample size falls below ``m / 2``
  the particles are resampled (systematic). The simulation ends with a rollout
  from a particle drawn by weight;
* otherwise a child drawn uniformly (each was generated once), with its stored
  reward.

A node whose particles are all terminal ends the simulation, as does the
``max_depth``-th step (whose reward is that of one particle's step).

Fixed capacity: ``num_sims + 1`` nodes of ``m`` particles each; a widening that
finds no free observation slot (``max_obs``) or no free node draws an existing
child, or with none rolls out from one particle's step, and is counted in
``obs_overflow`` / ``node_overflow``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.beliefs.weighted import systematic_resample
from pomdpjax.policies import Planner
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.solvers.tree import search_key
from pomdpjax.solvers.widening import (TimedWideningPlanner, widening_planner, WideningConfig,
                                       WideningTree, add_node, apply_path,
                                       check_widening_model, draw_log_weighted, empty_path,
                                       init_widening_tree, leaf_estimate, read_node,
                                       seed_root_action,
                                       record_step, select_slot, widen_action, widen_limit)

__all__ = ["pft", "pft_from_config", "pft_timed_from_config", "PftNodes", "simulate",
           "run_simulations", "search", "start_tree", "particle_filter_step"]


@pytree_dataclass
class PftNodes:
    """PFT-DPW's per-node beliefs (the tree's ``extra``): ``N`` nodes, ``m`` particles.

    Attributes:
      states: pytree of states, leading axes ``[N, m]``.
      log_w: float32[N, m], normalised log weights (logsumexp 0).
      reward: float32[N], the expected reward of the step into the node.
    """

    states: Any
    log_w: jax.Array
    reward: jax.Array


def _take(tree: Any, i: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _all_terminal(model: Any, states: Any) -> jax.Array:
    return jnp.all(jax.vmap(lambda s: jnp.asarray(model.is_terminal(s), bool))(states))


def particle_filter_step(key: jax.Array, model: Any, states: Any, log_w: jax.Array,
                         action: jax.Array) -> tuple:
    """``G_PF(m)``: one weighted particle-filter step of the belief ``(states,
    log_w)`` (``m`` particles, normalised log weights) under ``action``.

    Returns ``(next_states, next_log_w, reward, step)``: the moved particles,
    their normalised log weights given the observation one particle (drawn by
    weight) emitted, the weighted mean reward, and that particle's ``Step``."""
    m = log_w.shape[0]
    k_pick, k_obs, k_move, k_res = jax.random.split(key, 4)
    i = draw_log_weighted(jax.random.uniform(k_pick), log_w, jnp.ones((m,), bool))
    one = model.step(k_obs, _take(states, i), action)
    outs = jax.vmap(model.step, in_axes=(0, 0, None))(jax.random.split(k_move, m), states, action)
    term = jax.vmap(lambda s: jnp.asarray(model.is_terminal(s), bool))(states)
    moved = jax.tree_util.tree_map(
        lambda a, b: jnp.where(term.reshape((m,) + (1,) * (a.ndim - 1)), b, a),
        outs.next_state, states)
    r_i = jnp.where(term, 0.0, jnp.asarray(outs.reward, jnp.float32))
    w = jnp.exp(log_w - jax.nn.logsumexp(log_w))
    reward = jnp.sum(w * r_i)
    log_z = jax.vmap(lambda s: jnp.asarray(model.obs_log_prob(one.observation, s, action),
                                           jnp.float32))(moved)
    lw = log_w + log_z
    tot = jax.nn.logsumexp(lw)
    lw = jnp.where(jnp.isfinite(tot), lw - tot, jnp.full((m,), -jnp.log(float(m))))
    ess = 1.0 / jnp.sum(jnp.exp(2.0 * lw))
    idx = jnp.where(ess < m / 2.0, systematic_resample(k_res, lw), jnp.arange(m))
    lw = jnp.where(ess < m / 2.0, jnp.full((m,), -jnp.log(float(m))), lw)
    return _take(moved, idx), lw.astype(jnp.float32), reward, one


def _step(cfg: WideningConfig, model: Any, tree: WideningTree, keys: tuple, node: jax.Array,
          d: jax.Array) -> dict:
    """One tree step at ``node``, reading ``tree`` and writing nothing: returns
    what it did (``view``, ``slot``, the slot's new ``kids`` / ``counts``, the new
    belief, the leaf state, ``reward``, ``go_on``, ``stop``)."""
    k_act, k_sel, k_pf, k_draw, k_leaf = keys
    nodes: PftNodes = tree.extra
    n_cap = tree.capacity
    states, log_w = _take(nodes.states, node), nodes.log_w[node]
    view = widen_action(cfg, model, read_node(tree, node), k_act, _take(states, 0))
    slot = select_slot(jax.random.uniform(k_sel), view.row, cfg.exploration_const)
    a = view.actions[slot]
    kids, cnt = view.children[slot], view.counts[slot]
    used = kids >= 0
    nch = used.sum().astype(jnp.int32)
    n_ba = jnp.maximum(view.row[slot, 0], 0.0)
    widen = nch.astype(jnp.float32) <= widen_limit(cfg.k_observation, cfg.alpha_observation, n_ba)
    has_free, room = nch < kids.shape[0], tree.num_nodes < n_cap
    branch = d + 1 < cfg.max_depth
    new_s, new_lw, r_bar, one = particle_filter_step(k_pf, model, states, log_w, a)
    is_new = branch & widen & has_free & room
    is_draw = branch & ~is_new & (nch > 0)
    j = jnp.where(is_new, nch, draw_log_weighted(jax.random.uniform(k_draw),
                                                 jnp.zeros(used.shape, jnp.float32), used))
    child = jnp.where(is_new, tree.num_nodes, kids[j])
    c_safe = jnp.clip(child, 0, n_cap - 1)
    # a new node: roll out from one of its particles; no node: from one particle's step
    i = draw_log_weighted(jax.random.uniform(k_leaf), new_lw, jnp.ones(new_lw.shape, bool))
    leaf_state = _where(is_new, _take(new_s, i), one.next_state)
    reward = jnp.where(is_new, r_bar, jnp.where(is_draw, nodes.reward[c_safe],
                                               jnp.asarray(one.reward, jnp.float32)))
    stop = jnp.where(is_draw, _all_terminal(model, _take(nodes.states, c_safe)),
                     jnp.where(is_new, _all_terminal(model, new_s),
                               jnp.asarray(one.done, bool) | ~branch))
    at_j = jnp.arange(kids.shape[0]) == j
    return dict(view=view, slot=slot, child=child, kids=jnp.where(at_j & is_new, child, kids),
                counts=cnt + (at_j & is_new).astype(jnp.int32), new=is_new, new_states=new_s,
                new_log_w=new_lw, new_reward=r_bar, state=leaf_state, reward=reward,
                go_on=is_draw, stop=stop, obs_full=branch & widen & ~has_free,
                node_full=branch & widen & has_free & ~room)


def _where(c: jax.Array, x: Any, y: Any) -> Any:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), x, y)


def simulate(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array) -> WideningTree:
    """One PFT-DPW simulation from the root belief (node 0's particles): a
    descent that reads the tree, a rollout, the record written back."""
    depth, gamma = int(cfg.max_depth), cfg.gamma(model)
    k_loop, k_leaf = jax.random.split(key)
    nodes: PftNodes = tree.extra
    root = _take(nodes.states, 0)
    i32 = lambda v: jnp.asarray(v, jnp.int32)                           # noqa: E731
    no = jnp.asarray(False)
    c0 = dict(key=k_loop, node=i32(0), state=_take(root, 0), depth=i32(0),
              in_tree=jnp.asarray(True), stop=_all_terminal(model, root),
              rec=empty_path(tree, depth), rewards=jnp.zeros((depth,), jnp.float32), new=no,
              new_states=root, new_log_w=nodes.log_w[0], new_reward=jnp.zeros((), jnp.float32),
              new_parent=i32(0), new_slot=i32(0), obs_full=no, node_full=no)

    def cond(c):
        return c["in_tree"] & (~c["stop"]) & (c["depth"] < depth)

    def body(c):
        k, *keys = jax.random.split(c["key"], 6)
        node, d = c["node"], c["depth"]
        st = _step(cfg, model, tree, tuple(keys), node, d)
        at = jnp.arange(depth) == d
        return dict(key=k, node=jnp.where(st["go_on"], st["child"], node), state=st["state"],
                    depth=d + 1, in_tree=st["go_on"], stop=st["stop"],
                    rec=record_step(c["rec"], d, node, st["slot"], st["view"], st["kids"],
                                    st["counts"]),
                    rewards=jnp.where(at, st["reward"], c["rewards"]), new=st["new"],
                    new_states=_where(st["new"], st["new_states"], c["new_states"]),
                    new_log_w=jnp.where(st["new"], st["new_log_w"], c["new_log_w"]),
                    new_reward=jnp.where(st["new"], st["new_reward"], c["new_reward"]),
                    new_parent=node, new_slot=st["slot"],
                    obs_full=c["obs_full"] | st["obs_full"],
                    node_full=c["node_full"] | st["node_full"])

    c = jax.lax.while_loop(cond, body, c0)
    steps_left = jnp.where(c["stop"] | c["in_tree"], 0, depth - c["depth"])
    value = leaf_estimate(cfg, k_leaf, model, c["state"], steps_left, gamma)
    if cfg.leaf_value is not None:                 # a new node: its particles' mean value
        w = jnp.exp(c["new_log_w"] - jax.nn.logsumexp(c["new_log_w"]))
        v = jax.vmap(lambda s: jnp.asarray(cfg.leaf_value(s, steps_left), jnp.float32).reshape(
            ()))(c["new_states"])
        value = jnp.where(c["new"] & (steps_left > 0), jnp.sum(w * v), value)
    tree = apply_path(tree, c["rec"], c["depth"], c["rewards"], value, gamma)
    tree, made = add_node(cfg, model, tree, _take(c["new_states"], 0), c["new_parent"],
                          c["new_slot"], c["depth"], c["new"])
    nodes = tree.extra
    nodes = PftNodes(
        jax.tree_util.tree_map(lambda b, x: b.at[made].set(x, mode="drop"), nodes.states,
                               c["new_states"]),
        nodes.log_w.at[made].set(c["new_log_w"], mode="drop"),
        nodes.reward.at[made].set(c["new_reward"], mode="drop"))
    return dataclasses.replace(tree, extra=nodes,
                               obs_overflow=tree.obs_overflow + c["obs_full"].astype(jnp.int32),
                               node_overflow=tree.node_overflow + c["node_full"].astype(jnp.int32))


def run_simulations(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array,
                    sample_root: Any, start: Any, count: int) -> WideningTree:
    """Simulations ``start .. start+count-1`` (``fold_in(key, i)`` for the
    ``i``-th; ``sample_root`` is unused: the root belief is node 0's particles)."""
    del sample_root

    def body(i, t):
        return simulate(cfg, model, t, jax.random.fold_in(key, i))

    start = jnp.asarray(start, jnp.int32)
    return jax.lax.fori_loop(start, start + int(count), body, tree)


def start_tree(cfg: WideningConfig, model: Any, belief: Any, key: jax.Array) -> tuple:
    """``(tree, sims_key)``: the tree holding the root belief, ``m`` states drawn
    from ``belief`` with equal weights (the root's first action
    ``cfg.root_action``'s where set: :func:`seed_root_action`)."""
    m, n = int(cfg.num_particles), cfg.capacity
    k_init, k_sims = jax.random.split(search_key(key))
    root = jax.vmap(belief.sample)(jax.random.split(k_init, m))
    states = jax.tree_util.tree_map(
        lambda x: jnp.zeros((n,) + x.shape, x.dtype).at[0].set(x), root)
    log_w = jnp.full((n, m), -jnp.log(float(m)), jnp.float32)
    nodes = PftNodes(states, log_w, jnp.zeros((n,), jnp.float32))
    tree = init_widening_tree(cfg, model, _take(root, 0), nodes)
    return seed_root_action(cfg, model, tree, jax.random.fold_in(key, 1), belief), k_sims


def search(cfg: WideningConfig, model: Any, belief: Any, key: jax.Array) -> WideningTree:
    """The tree of ``cfg.num_sims`` simulations from ``belief``."""
    tree, k_sims = start_tree(cfg, model, belief, key)
    return run_simulations(cfg, model, tree, k_sims, None, 0, cfg.num_sims)


def _check(model: Any, belief: Any, cfg: WideningConfig) -> None:
    check_widening_model(model, cfg, "PFT-DPW")
    if not callable(getattr(belief, "sample", None)):
        raise TypeError(f"PFT-DPW needs a belief with sample(key) -> state, got "
                        f"{type(belief).__name__}")


def pft_from_config(cfg: WideningConfig, name: str = "pft") -> Planner:
    """A PFT-DPW :class:`~pomdpjax.policies.Planner` (a fresh tree per ``plan``;
    ``update`` is the belief's own; planner state ``()``). Children are never
    merged (``match_obs`` is off: each is its own particle belief)."""
    cfg = dataclasses.replace(cfg, match_obs=False)

    return widening_planner(cfg, search, _check, name)


def pft(num_sims: int = 1000, max_depth: int = 20, **settings: Any) -> Planner:
    """A PFT-DPW planner; ``settings``: those of
    :class:`~pomdpjax.solvers.widening.WideningConfig` (``num_particles`` is ``m``)."""
    return pft_from_config(WideningConfig(num_sims=num_sims, max_depth=max_depth, **settings))


def pft_timed_from_config(cfg: WideningConfig, time_limit_s: float, chunk_sims: int = 256,
                       name: str = "pft") -> TimedWideningPlanner:
    """PFT-DPW planning ``time_limit_s`` seconds per ``plan`` call, host side
    (:class:`~pomdpjax.solvers.widening.TimedWideningPlanner`; ``cfg.num_sims`` caps a
    call and sizes the tree)."""
    base = pft_from_config(cfg, name)
    cfg = dataclasses.replace(cfg, match_obs=False)
    return TimedWideningPlanner(cfg, start_tree, run_simulations, time_limit_s, base.init,
                                base.update, chunk_sims, name)
