"""The fixed-capacity tree of the progressive-widening searches (POMCPOW, PFT-DPW).

Both searches grow belief nodes whose actions and observation children are added
by progressive widening: a node visited ``N`` times gets a new action while it
has at most ``k_action N^alpha_action`` of them, and an action visited ``n``
times gets a new observation child while it has at most ``k_observation
n^alpha_observation``. So after any number of simulations every node has at most
``ceil(k N^alpha)`` children of either kind (and none before its first visit).

Layout, for a capacity of ``N`` nodes, ``A`` action slots and ``K`` observation
slots per (node, action)::

    stats        float32[N, A+1, 2]  rows 0..A-1: (visits, Q) of each action slot,
                                     visits -1 = no action in the slot (not yet
                                     widened, or illegal); row A: (node visits, 0)
    actions      [N, A, *action]     each slot's action (int32 for Discrete models,
                                     the Box's float array otherwise)
    num_actions  int32[N]            slots in use (action widening fills them in order)
    children     int32[N, A, K]      child node of each observation slot, -1 = none
    counts       int32[N, A, K]      times each child was generated (POMCPOW draws
                                     an existing child in proportion to them)
    depth, parent, parent_slot  int32[N]   (parent -1 at the root and for unused nodes)
    num_nodes, num_sims, node_overflow, obs_overflow   int32 scalars
    extra        pytree              the search's per-node data (POMCPOW: each
                                     node's observation and weighted particles;
                                     PFT-DPW: each node's particle belief and reward)

Every function here is pure and jit / vmap-able; nothing loops in Python over
nodes, particles or simulations.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.specs import Box, Discrete
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.sampling import key_uniform, pick, split_pair
from pomdpjax.solvers.timed import check_time_budget

__all__ = ["widening_planner",
           "WideningConfig", "WideningTree", "init_widening_tree", "widen_limit",
           "check_widening_model", "action_spec_of", "default_action", "widen_action",
           "select_slot", "best_slot", "widening_info", "rollout_any", "leaf_estimate",
           "draw_log_weighted", "tree_bound", "NodeView", "read_node", "empty_path",
           "record_step", "apply_path", "add_node", "seed_root_action",
           "TimedWideningPlanner",
           "TIMED_MAX_SIMS"]


def _pos_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) <= 0:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")


def _positive(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or \
            not math.isfinite(float(v)) or float(v) <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _alpha(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or \
            not (0.0 < float(v) < 1.0):
        raise ValueError(f"{name} must be in the open interval (0, 1), got {v!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class WideningConfig:
    """Settings of a progressive-widening search (static).

    Attributes:
      num_sims: simulations per ``plan`` call (> 0).
      max_depth: steps per simulation, tree plus rollout (> 0).
      discount: γ of the search; ``None``: the model's.
      exploration_const: UCB1's ``c`` in ``Q + c sqrt(log(N + 1) / n)`` (>= 0).
      k_action, alpha_action: action widening, a new action while a node visited
        ``N`` times has at most ``k_action N^alpha_action`` (``k > 0``, ``alpha``
        in (0, 1)).
      k_observation, alpha_observation: observation widening, the same rule for
        the children of a (node, action).
      action_widening: ``None``: on for ``Box`` actions, off for ``Discrete`` ones
        (off: every legal action is a child of every node from the start).
      num_particles: POMCPOW: weighted particles kept per node (reservoir
        sampling past it); PFT-DPW: ``m``, the particles of every belief node.
      max_actions: action slots per node; ``None``: the model's action count
        without action widening, else ``ceil(k_action num_sims^alpha_action)``
        (at most the action count of a Discrete model, at most 64).
      max_obs: observation slots per (node, action); ``None``:
        ``ceil(k_observation num_sims^alpha_observation)``, at most ``num_obs``
        when the model declares it, at most 64.
      max_nodes: node capacity; ``None``: ``num_sims + 1`` (one new node per
        simulation at most, so it never overflows).
      rollout_policy: ``(key, state) -> action``; ``None``: uniform over the legal
        actions (Discrete) or over the box (Box).
      match_obs: POMCPOW: a generated observation equal to a child's (every leaf
        equal) joins that child instead of making a new one.
      leaf_value: ``None`` (a rollout values a new leaf), or ``(state, steps_left)
        -> float32``, a value estimate used instead (POMCPOW.jl's
        ``estimate_value``, e.g. the fully observable MDP's value); PFT-DPW averages
        it over the new node's particles by weight.
      root_action: ``None``, or ``(key, belief) -> action``: the first action the
        root holds, before any widening (POMCPOW.jl's ``next_action`` at a root
        without children, e.g. VDP Tag's ``RootToNextMLFirst``); later actions
        are widened as at any node. Used only where actions are widened.
    """

    num_sims: int
    max_depth: int
    discount: float | None = None
    exploration_const: float = math.sqrt(2.0)
    k_action: float = 10.0
    alpha_action: float = 0.5
    k_observation: float = 10.0
    alpha_observation: float = 0.5
    action_widening: bool | None = None
    num_particles: int = 20
    max_actions: int | None = None
    max_obs: int | None = None
    max_nodes: int | None = None
    rollout_policy: Callable | None = None
    match_obs: bool = True
    leaf_value: Callable | None = None
    root_action: Callable | None = None

    def __post_init__(self):
        _pos_int("num_sims", self.num_sims)
        _pos_int("max_depth", self.max_depth)
        if self.discount is not None and not (0.0 < float(self.discount) <= 1.0):
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        c = self.exploration_const
        if isinstance(c, bool) or not math.isfinite(float(c)) or float(c) < 0:
            raise ValueError(f"exploration_const must be a finite number >= 0, got {c!r}")
        _positive("k_action", self.k_action)
        _positive("k_observation", self.k_observation)
        _alpha("alpha_action", self.alpha_action)
        _alpha("alpha_observation", self.alpha_observation)
        _pos_int("num_particles", self.num_particles)
        for name in ("max_actions", "max_obs"):
            if getattr(self, name) is not None:
                _pos_int(name, getattr(self, name))
        if self.max_nodes is not None:
            _pos_int("max_nodes", self.max_nodes)
            if int(self.max_nodes) < 2:
                raise ValueError(f"max_nodes must be >= 2, got {self.max_nodes}")
        if self.rollout_policy is not None and not callable(self.rollout_policy):
            raise TypeError("rollout_policy must be a function (key, state) -> action")
        if self.leaf_value is not None and not callable(self.leaf_value):
            raise TypeError("leaf_value must be a function (state, steps_left) -> value")
        if self.root_action is not None and not callable(self.root_action):
            raise TypeError("root_action must be a function (key, belief) -> action")

    @property
    def capacity(self) -> int:
        """Nodes the tree holds: ``max_nodes``, else ``num_sims + 1``."""
        return int(self.max_nodes) if self.max_nodes is not None else int(self.num_sims) + 1

    def gamma(self, model: Any) -> float:
        return float(model.discount if self.discount is None else self.discount)

    def widens_actions(self, model: Any) -> bool:
        """Whether actions are added by progressive widening on ``model``."""
        if self.action_widening is not None:
            return bool(self.action_widening)
        return isinstance(action_spec_of(model), Box)

    def action_slots(self, model: Any) -> int:
        """``A``: action slots per node (see ``max_actions``)."""
        if self.max_actions is not None:
            return int(self.max_actions)
        spec = action_spec_of(model)
        n = spec.n if isinstance(spec, Discrete) else 64
        if not self.widens_actions(model):
            return n
        return max(1, min(n, 64, tree_bound(self.k_action, self.alpha_action, self.num_sims)))

    def obs_slots(self, model: Any) -> int:
        """``K``: observation slots per (node, action) (see ``max_obs``)."""
        if self.max_obs is not None:
            return int(self.max_obs)
        k = min(64, tree_bound(self.k_observation, self.alpha_observation, self.num_sims))
        n = getattr(model, "num_obs", None)
        if self.match_obs and isinstance(n, (int, np.integer)) and 0 < int(n):
            k = min(k, int(n))
        return max(1, k)


def tree_bound(k: float, alpha: float, visits: Any) -> Any:
    """``ceil(k visits^alpha)`` (0 for no visits): the most children progressive
    widening gives a node or action visited ``visits`` times. On ints it returns
    an int; on arrays, an array."""
    if isinstance(visits, (int, np.integer)):
        return 0 if visits <= 0 else int(math.ceil(float(k) * float(visits) ** float(alpha)))
    v = np.asarray(visits, np.float64)
    return np.where(v > 0, np.ceil(float(k) * np.maximum(v, 1.0) ** float(alpha)), 0).astype(int)


def widen_limit(k: float, alpha: float, visits: jax.Array) -> jax.Array:
    """float32 ``k visits^alpha`` (0 at no visits): widen while children <= it."""
    v = jnp.asarray(visits, jnp.float32)
    return jnp.where(v > 0, float(k) * jnp.maximum(v, 1.0) ** float(alpha), 0.0)


def action_spec_of(model: Any) -> Discrete | Box:
    """The model's action spec (``Discrete(num_actions)`` without one)."""
    spec = getattr(model, "action_spec", None)
    if isinstance(spec, (Discrete, Box)):
        return spec
    return Discrete(int(model.num_actions))


def check_widening_model(model: Any, cfg: WideningConfig, planner: str,
                         needs_obs_weight: bool = True) -> None:
    """Raise a clear error unless ``model`` gives what the search needs: ``step``
    and ``init_state``, ``obs_log_prob`` (the particle weights), and for ``Box``
    actions a bounded box (new actions are drawn uniformly in it) and action
    widening."""
    if not hasattr(model, "step") or not hasattr(model, "init_state"):
        raise TypeError(f"{planner}: model must provide step(key, state, action) and "
                        "init_state(key)")
    spec = action_spec_of(model)
    if isinstance(spec, Box):
        if spec.low is None or spec.high is None:
            raise ValueError(f"{planner}: a Box action spec needs finite low and high (new "
                             f"actions are drawn uniformly in the box), got {spec}")
        if cfg.action_widening is False:
            raise ValueError(f"{planner}: action_widening=False needs a finite action set; the "
                             f"model's actions are continuous ({spec})")
    if needs_obs_weight and getattr(type(model), "obs_log_prob", None) in (
            None, _protocol_obs_log_prob()):
        raise TypeError(f"{planner} weights particles by Z(o | s, a, s'): the model "
                        f"{type(model).__name__} must define obs_log_prob(observation, "
                        f"next_state, action)")


def _protocol_obs_log_prob():
    from pomdpjax.models.protocol import POMDP

    return POMDP.obs_log_prob


def default_action(model: Any) -> jax.Array:
    """A placeholder action of the model's dtype and shape (zeros)."""
    spec = action_spec_of(model)
    if isinstance(spec, Box):
        return jnp.zeros(spec.shape, spec.dtype)
    return jnp.zeros((), jnp.int32)


def _uniform_box(key: jax.Array, spec: Box) -> jax.Array:
    lo, hi = jnp.asarray(spec.low_array, spec.dtype), jnp.asarray(spec.high_array, spec.dtype)
    return lo + (hi - lo) * jax.random.uniform(key, spec.shape, spec.dtype)


@pytree_dataclass
class WideningTree:
    """A progressive-widening tree of fixed capacity (layout: module docstring).

    Read it through the properties: ``node_visits`` int32[N], ``action_visits``
    int32[N, A], ``q_values`` float32[N, A], ``action_used`` bool[N, A],
    ``num_children`` int32[N, A].
    """

    stats: jax.Array
    actions: jax.Array
    num_actions: jax.Array
    children: jax.Array
    counts: jax.Array
    depth: jax.Array
    parent: jax.Array
    parent_slot: jax.Array
    num_nodes: jax.Array
    num_sims: jax.Array
    node_overflow: jax.Array
    obs_overflow: jax.Array
    extra: Any = ()

    @property
    def capacity(self) -> int:
        return self.stats.shape[-3]

    @property
    def node_visits(self) -> jax.Array:
        return self.stats[..., -1, 0].astype(np.int32)

    @property
    def action_visits(self) -> jax.Array:
        return self.stats[..., :-1, 0].clip(0).astype(np.int32)

    @property
    def q_values(self) -> jax.Array:
        return self.stats[..., :-1, 1]

    @property
    def action_used(self) -> jax.Array:
        return self.stats[..., :-1, 0] >= 0

    @property
    def num_children(self) -> jax.Array:
        return (self.children >= 0).sum(-1).astype(np.int32)

    @property
    def tree_full(self) -> jax.Array:
        return (self.node_overflow + self.obs_overflow) > 0


def _slot_row(model: Any, cfg: WideningConfig, state: Any, a_cap: int) -> tuple:
    """A node's first ``stats`` rows, ``actions`` and ``num_actions``: without
    action widening every legal action is in its slot; with it, none yet."""
    spec = action_spec_of(model)
    stats = jnp.zeros((a_cap + 1, 2), jnp.float32)
    if cfg.widens_actions(model):
        stats = stats.at[:a_cap, 0].set(-1.0)
        shape = tuple(spec.shape) if isinstance(spec, Box) else ()
        acts = jnp.broadcast_to(default_action(model), (a_cap,) + shape)
        return stats, acts, jnp.zeros((), jnp.int32)
    legal = jnp.asarray(model.legal_actions(state), bool).reshape((-1,))[:a_cap]
    stats = stats.at[:a_cap, 0].set(jnp.where(legal, 0.0, -1.0))
    return stats, jnp.arange(a_cap, dtype=jnp.int32), jnp.asarray(a_cap, jnp.int32)


def init_widening_tree(cfg: WideningConfig, model: Any, root_state: Any,
                       extra: Any = ()) -> WideningTree:
    """An empty tree holding only the root (node 0), whose actions come from
    ``root_state`` (legal actions) when actions are not widened."""
    n, a, k = cfg.capacity, cfg.action_slots(model), cfg.obs_slots(model)
    row, acts, na = _slot_row(model, cfg, root_state, a)
    empty_row = jnp.zeros((a + 1, 2), jnp.float32).at[:a, 0].set(-1.0)
    z = jnp.zeros((), jnp.int32)
    return WideningTree(
        stats=jnp.broadcast_to(empty_row, (n, a + 1, 2)).at[0].set(row),
        actions=jnp.broadcast_to(acts, (n,) + acts.shape),
        num_actions=jnp.zeros((n,), jnp.int32).at[0].set(na),
        children=jnp.full((n, a, k), -1, jnp.int32), counts=jnp.zeros((n, a, k), jnp.int32),
        depth=jnp.zeros((n,), jnp.int32), parent=jnp.full((n,), -1, jnp.int32),
        parent_slot=jnp.full((n,), -1, jnp.int32),
        num_nodes=jnp.ones((), jnp.int32), num_sims=z, node_overflow=z, obs_overflow=z,
        extra=extra)


def seed_root_action(cfg: WideningConfig, model: Any, tree: WideningTree, key: jax.Array,
                     belief: Any) -> WideningTree:
    """``tree`` with ``cfg.root_action(key, belief)`` in the root's first action
    slot (no visits yet, ``num_actions`` 1), where ``root_action`` is set and
    actions are widened; else ``tree`` unchanged. Call it on an empty tree."""
    if cfg.root_action is None or not cfg.widens_actions(model):
        return tree
    a = jnp.asarray(cfg.root_action(key, belief), tree.actions.dtype)
    chex.assert_shape(a, tree.actions.shape[2:])
    return dataclasses.replace(tree, actions=tree.actions.at[0, 0].set(a),
                               stats=tree.stats.at[0, 0].set(0.0),
                               num_actions=tree.num_actions.at[0].set(1))


@pytree_dataclass
class NodeView:
    """What one tree step reads of its node, all at once. The descent never
    writes the tree: it records the rows it changed (:func:`record_step`) and
    :func:`apply_path` writes them after it (writes inside the loop made XLA copy
    whole arrays at every step).

    Attributes: ``row`` float32[A+1, 2] (the node's ``stats``), ``actions`` [A,
    ...], ``num_actions`` int32, ``children`` / ``counts`` int32[A, K]."""

    row: jax.Array
    actions: jax.Array
    num_actions: jax.Array
    children: jax.Array
    counts: jax.Array


def read_node(tree: WideningTree, node: jax.Array) -> NodeView:
    """The node's rows (one gather per array)."""
    return NodeView(tree.stats[node], tree.actions[node], tree.num_actions[node],
                    tree.children[node], tree.counts[node])


def widen_action(cfg: WideningConfig, model: Any, view: NodeView, key: jax.Array,
                 state: Any) -> NodeView:
    """Action widening on a node's rows (reached with ``state``): when actions
    are widened, the node has ``m`` actions, ``m <= k_action N^alpha_action`` for
    its visits ``N`` and ``m < A``, add one in slot ``m``: uniform in the box
    (Box), or uniform over the legal actions not yet in a slot (Discrete; none
    left: nothing added)."""
    if not cfg.widens_actions(model):
        return view
    a_cap = view.row.shape[0] - 1
    m = view.num_actions
    want = (m.astype(jnp.float32) <= widen_limit(cfg.k_action, cfg.alpha_action,
                                                 view.row[-1, 0])) & (m < a_cap)
    spec = action_spec_of(model)
    if isinstance(spec, Box):
        a, ok = _uniform_box(key, spec), want
    else:
        legal = jnp.asarray(model.legal_actions(state), bool).reshape((-1,))
        ids = jnp.arange(legal.shape[0], dtype=jnp.int32)
        used = ((view.actions[:, None] == ids[None, :]) & (view.row[:-1, 0] >= 0)[:, None]).any(0)
        free = legal & ~used
        a = pick(key_uniform(key), free).astype(jnp.int32)
        ok = want & free.any()
    at = (jnp.arange(a_cap) == m) & ok
    shape = (a_cap,) + (1,) * (view.actions.ndim - 1)
    return dataclasses.replace(
        view, actions=jnp.where(at.reshape(shape), a, view.actions),
        row=view.row.at[:-1].set(jnp.where(at[:, None], 0.0, view.row[:-1])),
        num_actions=m + ok.astype(jnp.int32))


def empty_path(tree: WideningTree, depth: int) -> dict:
    """The per-depth record of one descent: each step's node and slot and the
    node's rows after the step (``rows`` [D, A+1, 2], ``actions`` [D, A, ...],
    ``num_actions`` [D], the slot's ``children`` / ``counts`` [D, K]). The
    descent reads the tree and writes nothing; :func:`apply_path` writes the
    record back after it (a write inside the loop made XLA copy whole arrays at
    every step)."""
    a1, k = tree.stats.shape[-2], tree.children.shape[-1]
    return dict(path=jnp.zeros((depth, 2), jnp.int32),
                rows=jnp.zeros((depth, a1, 2), jnp.float32),
                actions=jnp.zeros((depth,) + tree.actions.shape[1:], tree.actions.dtype),
                num_actions=jnp.zeros((depth,), jnp.int32),
                children=jnp.zeros((depth, k), jnp.int32), counts=jnp.zeros((depth, k), jnp.int32))


def record_step(rec: dict, d: jax.Array, node: jax.Array, slot: jax.Array, view: NodeView,
                kids: jax.Array, counts: jax.Array) -> dict:
    """``rec`` with step ``d``: ``(node, slot)``, the node's (widened) rows and the
    slot's new ``kids`` / ``counts`` (one-hot selects over the short depth axis)."""
    at = jnp.arange(rec["path"].shape[0]) == d

    def put(buf, x):
        return jnp.where(at.reshape((-1,) + (1,) * (buf.ndim - 1)), x, buf)

    return dict(path=put(rec["path"], jnp.stack([node, slot])), rows=put(rec["rows"], view.row),
                actions=put(rec["actions"], view.actions),
                num_actions=put(rec["num_actions"], view.num_actions),
                children=put(rec["children"], kids), counts=put(rec["counts"], counts))


def apply_path(tree: WideningTree, rec: dict, n_steps: jax.Array, rewards: jax.Array,
               value: jax.Array, gamma: float) -> WideningTree:
    """Write a descent's record back with its backup: each step's (visits, Q)
    gets its discounted return-to-go (``rewards`` float32[D], the leaf ``value``
    after ``n_steps`` steps), each node one visit; the rows, actions and child
    tables recorded are written in one scatter per array."""
    from pomdpjax.solvers.tree import _returns_to_go

    depth, n_cap = rec["path"].shape[0], tree.capacity
    a_cap = tree.stats.shape[-2] - 1
    at_leaf = jnp.arange(depth + 1) == n_steps
    r = jnp.concatenate([rewards, jnp.zeros((1,), jnp.float32)])
    returns = _returns_to_go(r + jnp.where(at_leaf, value, 0.0), gamma)
    idx = jnp.where(jnp.arange(depth) < n_steps, rec["path"][:, 0], n_cap)
    slot = rec["path"][:, 1]
    rows = rec["rows"]
    at_slot = (jnp.arange(a_cap + 1)[None, :] == slot[:, None])[..., None]      # [D, A+1, 1]
    old = jnp.take_along_axis(rows, slot[:, None, None].repeat(2, -1), 1)[:, 0]   # [D, 2]
    n_new = jnp.maximum(old[:, 0], 0.0) + 1.0
    q_new = old[:, 1] + (returns - old[:, 1]) / n_new
    rows = jnp.where(at_slot, jnp.stack([n_new, q_new], -1)[:, None, :], rows)
    rows = rows.at[:, a_cap, 0].add(1.0)
    return dataclasses.replace(
        tree, stats=tree.stats.at[idx].set(rows, mode="drop"),
        actions=tree.actions.at[idx].set(rec["actions"], mode="drop"),
        num_actions=tree.num_actions.at[idx].set(rec["num_actions"], mode="drop"),
        children=tree.children.at[idx, slot].set(rec["children"], mode="drop"),
        counts=tree.counts.at[idx, slot].set(rec["counts"], mode="drop"),
        num_sims=tree.num_sims + 1)


def add_node(cfg: WideningConfig, model: Any, tree: WideningTree, state: Any, parent: jax.Array,
             slot: jax.Array, depth: jax.Array, make: jax.Array) -> tuple[WideningTree, jax.Array]:
    """When ``make`` (bool), a new node (index ``num_nodes``, its actions from
    ``state``) under ``(parent, slot)`` (the parent's child table is written by
    :func:`apply_path`). Returns ``(tree, index)``; the index is ``capacity`` (out
    of range, writes dropped) when not ``make``."""
    idx = jnp.where(make, tree.num_nodes, tree.capacity)
    row, acts, na = _slot_row(model, cfg, state, tree.stats.shape[-2] - 1)
    return dataclasses.replace(
        tree, stats=tree.stats.at[idx].set(row, mode="drop"),
        actions=tree.actions.at[idx].set(acts, mode="drop"),
        num_actions=tree.num_actions.at[idx].set(na, mode="drop"),
        depth=tree.depth.at[idx].set(depth, mode="drop"),
        parent=tree.parent.at[idx].set(parent, mode="drop"),
        parent_slot=tree.parent_slot.at[idx].set(slot, mode="drop"),
        num_nodes=tree.num_nodes + make.astype(jnp.int32)), idx


def select_slot(u: jax.Array, row: jax.Array, c: float) -> jax.Array:
    """UCB1 over the used slots of a node's ``stats`` row (float32[A+1, 2]):
    unvisited slots first, ties broken by ``u`` (as
    :func:`pomdpjax.solvers.tree.ucb1`)."""
    from pomdpjax.solvers.tree import ucb1

    return jnp.asarray(ucb1(c)(u, row, 0), jnp.int32)


def draw_log_weighted(u: jax.Array, log_w: jax.Array, valid: jax.Array) -> jax.Array:
    """int32 index drawn in proportion to ``exp(log_w)`` over the ``valid``
    entries (one uniform ``u``); all-zero weights: uniform over the valid ones."""
    lw = jnp.where(valid, log_w, -jnp.inf)
    mx = jnp.max(lw)
    w = jnp.where(valid & (lw > -jnp.inf), jnp.exp(lw - jnp.where(jnp.isfinite(mx), mx, 0.0)), 0.0)
    w = jnp.where(w.sum() > 0, w, valid.astype(jnp.float32))
    c = jnp.cumsum(w)
    i = jnp.sum(c <= u * c[-1])
    last = w.shape[0] - 1 - jnp.argmax(w[::-1] > 0)
    return jnp.minimum(i, last).astype(jnp.int32)


def best_slot(tree: WideningTree) -> jax.Array:
    """int32: the root's visited slot of highest Q (any used slot when none is
    visited; 0 when the root has none)."""
    q, n, used = tree.q_values[0], tree.action_visits[0], tree.action_used[0]
    ok = used & (n > 0)
    ok = jnp.where(ok.any(), ok, used)
    return jnp.argmax(jnp.where(ok, q, -jnp.inf)).astype(jnp.int32)


def widening_info(tree: WideningTree) -> dict:
    """The planner's info: scalars ``num_sims``, ``tree_full``, ``num_nodes``,
    ``obs_overflow``, ``node_overflow``; the root's ``visit_counts`` int32[A],
    ``q_values`` float32[A], ``root_actions`` (the slots' actions) and the
    ``tree``."""
    return {"num_sims": tree.num_sims, "tree_full": tree.tree_full,
            "num_nodes": tree.num_nodes, "obs_overflow": tree.obs_overflow,
            "node_overflow": tree.node_overflow, "visit_counts": tree.action_visits[0],
            "q_values": tree.q_values[0], "root_actions": tree.actions[0], "tree": tree}


def leaf_estimate(cfg: WideningConfig, key: jax.Array, model: Any, state: Any,
                  steps_left: jax.Array, gamma: float) -> jax.Array:
    """float32: the value of the ``steps_left`` steps after ``state`` (0 when
    none): ``cfg.leaf_value(state, steps_left)``, or a rollout
    (:func:`rollout_any` with ``cfg.rollout_policy``)."""
    if cfg.leaf_value is not None:
        v = jnp.asarray(cfg.leaf_value(state, steps_left), jnp.float32).reshape(())
    else:
        v = rollout_any(key, model, state, steps_left, gamma, cfg.rollout_policy)
    return jnp.where(steps_left > 0, v, 0.0)


def rollout_any(key: jax.Array, model: Any, state: Any, steps: jax.Array, gamma: float,
                policy: Callable | None = None) -> jax.Array:
    """float32 discounted return of at most ``steps`` rollout steps from ``state``
    (stops at a terminal state), for Discrete or Box actions: ``policy(key,
    state)``, or uniform over the legal actions / the box."""
    spec = action_spec_of(model)

    def act(k, s):
        if policy is not None:
            return policy(k, s)
        if isinstance(spec, Box):
            return _uniform_box(k, spec)
        return pick(key_uniform(k), jnp.asarray(model.legal_actions(s), bool))

    cast = (lambda a: jnp.asarray(a, spec.dtype)) if isinstance(spec, Box) else \
        (lambda a: jnp.asarray(a, jnp.int32))

    def cond(c):
        return (~c[2]) & (c[3] < steps)

    def body(c):
        k, s, _, t, g, ret = c
        if policy is not None:
            k, k_a, k_s = jax.random.split(k, 3)
        else:
            k, k_a = split_pair(k)
            k, k_s = split_pair(k)
        out = model.step(k_s, s, cast(act(k_a, s)))
        return (k, out.next_state, jnp.asarray(out.done, bool), t + 1, g * gamma,
                ret + g * jnp.asarray(out.reward, jnp.float32))

    c0 = (key, state, jnp.asarray(model.is_terminal(state), bool), jnp.zeros((), jnp.int32),
          jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32))
    return jax.lax.while_loop(cond, body, c0)[5]


#: The cap on a step's simulations (and so the tree's capacity) when a planner
#: built for planning by time is given more (``eval --time-per-step`` asks for
#: 200,000): a fresh tree is allocated at every step.
TIMED_MAX_SIMS = 50_000


@dataclasses.dataclass(frozen=True, eq=False)
class TimedWideningPlanner:
    """A progressive-widening planner whose ``plan`` runs host side for
    ``time_limit_s`` seconds: chunks of ``chunk_sims`` simulations on one tree
    (donated, updated in place) until the time passes or ``cfg.num_sims`` ran.

    ``init`` and ``update`` are the count-budget planner's (``update`` runs
    jit-compiled); ``plan(key, model, belief, state, time_limit_s=None) ->
    (action, state, info)`` adds ``elapsed_s`` to
    :func:`widening_info`. The kernels compile on the first call for a (model,
    belief) structure (that call's clock includes the compilation). Simulation
    ``i`` uses ``fold_in(key, i)``, so the tree equals the count-budget search's
    with the same key and number of simulations. Not jit-able: one episode per
    call.

    Attributes:
      cfg: the settings (``num_sims`` caps a call). start: ``(cfg, model,
      belief, key) -> (tree, sims_key)``. run: ``(cfg, model, tree, sims_key,
      sample_root, start, count) -> tree``. time_limit_s: seconds per call (> 0).
      init_fn, update_fn: the planner's. chunk_sims: simulations between clock
      reads. name: the planner's name.
    """

    cfg: WideningConfig
    start: Callable[..., Any]
    run: Callable[..., Any]
    time_limit_s: float
    init_fn: Callable[..., Any]
    update_fn: Callable[..., Any]
    chunk_sims: int = 256
    name: str = "timed"
    _jit: dict = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        check_time_budget(self.time_limit_s)
        _pos_int("chunk_sims", self.chunk_sims)

    def _kernels(self) -> tuple:
        if not self._jit:
            cfg, chunk = self.cfg, min(int(self.chunk_sims), int(self.cfg.num_sims))
            self._jit["start"] = jax.jit(lambda k, m, b: self.start(cfg, m, b, k))
            self._jit["grow"] = jax.jit(
                lambda t, first, ks, m, b: self.run(cfg, m, t, ks, b.sample, first, chunk),
                donate_argnums=0)
            self._jit["finish"] = jax.jit(lambda t: t.actions[0, best_slot(t)])
            self._jit["update"] = jax.jit(self.update_fn)
            self._jit["chunk"] = chunk
        j = self._jit
        return j["start"], j["grow"], j["finish"], j["chunk"]

    def init(self, key, model, belief):
        return self.init_fn(key, model, belief)

    def plan(self, key: jax.Array, model: Any, belief: Any, state: Any,
             time_limit_s: float | None = None) -> tuple:
        import time

        limit = self.time_limit_s if time_limit_s is None else float(time_limit_s)
        self.init_fn(key, model, belief)                     # the planner's checks
        start, grow, finish, chunk = self._kernels()
        t0 = time.perf_counter()
        tree, k_sims = start(key, model, belief)
        done, total = 0, int(self.cfg.num_sims)
        while done + chunk <= total:
            tree = grow(tree, np.int32(done), k_sims, model, belief)
            jax.block_until_ready(tree.num_sims)
            done += chunk
            if time.perf_counter() - t0 >= limit:
                break
        info = widening_info(tree)
        info["elapsed_s"] = time.perf_counter() - t0
        return finish(tree), state, info

    def update(self, key, model, belief, state, action, observation) -> tuple:
        self._kernels()
        return self._jit["update"](key, model, belief, state, action, observation)


def widening_planner(cfg: WideningConfig, search: Callable[..., WideningTree],
                     check: Callable[..., None], name: str):
    """The :class:`~pomdpjax.policies.Planner` of a progressive-widening search:
    ``plan`` checks ``(model, belief, cfg)``, searches a fresh tree with
    ``search(cfg, model, belief, key)`` and acts on :func:`best_slot` (info:
    :func:`widening_info`); ``update`` is the belief's own; the planner state is
    ``()``. POMCPOW's and PFT-DPW's ``*_from_config`` build theirs with it."""
    from pomdpjax.policies import Planner, belief_update

    def init(key, model, belief):
        check(model, belief, cfg)
        return ()

    def plan(key, model, belief, state):
        check(model, belief, cfg)
        tree = search(cfg, model, belief, key)
        return tree.actions[0, best_slot(tree)], state, widening_info(tree)

    return Planner(init, plan, belief_update, name)
