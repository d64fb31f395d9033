"""The shared fixed-capacity search tree of PO-UCT, POMCP (and PO-rollout's rollouts),
and one simulation over it with its seams: the selection rule, the leaf evaluation
and a per-step hook.

Layout (after mctx, with POMDP observation branching). A tree of capacity ``N``
nodes over ``A`` actions with observation tables of width ``K`` is a pytree of
fixed-size arrays::

    stats          float32[N, A+1, 2]  per node: rows 0..A-1 are (visits, Q) of each
                                       action, visits -1 = illegal; row A is
                                       (node visits, 0)
    branches       int32[N, A, K, W+1] per (node, action): (obs_key, child) of each
                                       observation seen, child -1 = "no child"
    links          int32[N, 3+W]       (depth, parent, parent_action, parent_obs);
                                       parent -1 at the root and for unused nodes
    num_nodes, num_sims, node_overflow, obs_overflow   int32 scalars
    extra          pytree                a search's own data, kept by its
                                       :class:`StepHook` (POMCP: the depth-one
                                       reservoirs), or ()

and reads through properties: ``node_visits`` int32[N], ``action_visits`` int32[N, A]
(prior counts included), ``q_values`` float32[N, A] (running mean of the return),
``legal`` bool[N, A], ``obs_keys`` / ``children`` int32[N, A, K], ``node_depth``,
``parent``, ``parent_action``, ``parent_obs`` int32[N].

Observation keys are exact. ``W`` is the width of ``model.obs_key``: 1 for an
int32 scalar key (every classic domain), ``W`` for an int32[W] vector (an
object-factored model's joint observation: the robot's part and one key per
object, :meth:`pomdpjax.models.objects.ObjectPOMDP.obs_key`). Children are
matched on the whole vector, so two joint observations share a branch only when
they are equal: no hashing, no collisions. For ``W > 1`` ``obs_keys`` is
int32[N, A, K, W] and ``parent_obs`` int32[N, W].

Why packed: under ``vmap`` every read at a per-lane index is an XLA gather and
every write a scatter, and at batch 1,000 their fixed cost per lane, not the
arithmetic, sets the speed (measured: two fewer gathers per descent step made a
batched Tiger search 15-25% faster). A descent step reads one ``stats`` row (UCB1
needs the counts, values, legality and node visits together) and one ``branches``
window, and records what it read on the path, so the backup reads nothing and
writes one scatter of (visits, Q) pairs; a new node is one ``stats`` row, one
``links`` row and one ``branches`` entry. Visit counts are stored as float32,
exact to 2**24 visits per action.

One simulation (:func:`simulate`) is a descent, one ``lax.while_loop`` of at most
``max_depth`` steps (no Python recursion): it picks actions by the selection rule
and follows the child whose observation key matches; the first observation not
yet in the table allocates one new node (at most one node per simulation, so
capacity ``num_sims + 1`` never overflows). Terminal states and ``max_depth`` end
it. The leaf evaluation then estimates the return of the steps left (0 when none
are left). Rewards are recorded along a fixed-length path of ``max_depth`` steps;
returns-to-go are computed by doubling, and the backup is one masked scatter over
the recorded tree part of the path.

The seams, each an argument of :func:`simulate` and :func:`run_simulations`:

* ``select`` (:data:`SelectionRule`, ``(u, row, depth) -> action``): UCB1 by
  default (:func:`ucb1`); it sees the node's ``stats`` row, the one read a step
  makes, and a uniform number of its own for tie-breaks.
* ``leaf`` (:data:`LeafEvaluation`, ``(key, model, state, steps_left, gamma) ->
  value``): a rollout by default (:func:`rollout_leaf` with the config's
  ``rollout_policy``: uniform over the legal actions, or domain knowledge), or a
  value function (:func:`value_leaf`).
* ``hook`` (:class:`StepHook`): per-step extras kept in ``SearchTree.extra``,
  seeing every tree step (:class:`TreeStep`); POMCP's depth-one reservoirs are
  one (:data:`pomdpjax.solvers.pomcp.RESERVOIR_HOOK`). No hook: no extras.

Example, a custom rule and a value function::

    greedy = lambda u, row, depth: jnp.argmax(jnp.where(row[:-1, 0] >= 0, row[:-1, 1], -jnp.inf))
    tree = run_simulations(cfg, model, tree, key, belief.sample, 0, cfg.num_sims,
                           select=greedy, leaf=value_leaf(lambda s, steps: v[s]))

With ``reuse_tree``, :func:`reroot` turns the subtree under the real action and
observation into the next step's tree (compacted to the front, same capacity).

Simulation ``i`` uses ``jax.random.fold_in(key, i)``: the tree depends only on the
key and the number of simulations, not on how they were chunked (see
:mod:`pomdpjax.solvers.timed`).

Keys. Each step of a simulation splits the carried key in two, ``(next, k)``
(:func:`pomdpjax.sampling.split_pair`: one Philox evaluation, its four words
two per key). ``k`` goes to ``model.step(k, ...)`` and to nothing else, so a
model may use its key as it likes (draw through ``jax.random`` or read its
bits). The step's own draw (the selection rule's tie-break number ``u``, or the
default rollout policy's action) reads the first 24 bits of ``next``'s data
(:func:`pomdpjax.sampling.key_uniform`); ``next`` is otherwise only the key of
the following split, whose Philox outputs are keyed by it and independent of its
bits. A user's rollout policy gets a key of its own (a three-way split). Two
keys a step, not three: measured 3.5% faster at batch 500 and 7.5% at batch 1
(Tiger). ``fold_in(key, depth)`` instead of a carried key was 7% faster at batch
500 but 26% slower at batch 1 (JAX does not inline its Philox ``fold_in``), so
the key is carried.

When an observation table is full (more distinct observations than ``K``) or the
node capacity is exhausted, the simulation treats the new observation as a leaf
(continues by rollout, allocates nothing) and counts it in ``obs_overflow`` /
``node_overflow``; :attr:`SearchTree.tree_full` reports either. Nothing overflows
silently.

Horizon convention: a simulation takes at most ``max_depth`` steps in total (tree
plus rollout), so the root Q-values estimate the ``max_depth``-step finite-horizon
values. (pomdp-py lets a fully grown tree take ``max_depth + 1`` steps while its
rollouts take ``max_depth``; a single horizon makes the values comparable with exact
finite-horizon solutions.)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.policies import legal_uniform_action
from pomdpjax.sampling import key_uniform, pick, split_pair
from pomdpjax.pytree import pytree_dataclass

__all__ = ["SearchTree", "TreeSearchConfig", "init_tree", "simulate", "run_simulations",
           "best_action", "root_info", "rollout", "check_tree_model", "obs_width",
           "preferred_actions_prior", "search_key", "uniform_legal_action", "reroot",
           "KeptTree", "reset_tree", "SelectionRule", "LeafEvaluation", "StepHook", "TreeStep",
           "ucb1", "rollout_leaf", "value_leaf", "obs_key_width", "key_vector", "keys_equal"]

RolloutPolicy = Callable[[jax.Array, Any], jax.Array]


@pytree_dataclass
class SearchTree:
    """A search tree of fixed capacity (see the module docstring for the layout).

    The properties work on one tree or a batch (leading axes), on JAX or NumPy
    arrays.
    """

    stats: jax.Array
    branches: jax.Array
    links: jax.Array
    num_nodes: jax.Array
    num_sims: jax.Array
    node_overflow: jax.Array
    obs_overflow: jax.Array
    extra: Any = ()

    @property
    def capacity(self) -> int:
        return self.stats.shape[-3]

    @property
    def num_actions(self) -> int:
        return self.stats.shape[-2] - 1

    @property
    def max_obs(self) -> int:
        return self.branches.shape[-2]

    @property
    def node_visits(self) -> jax.Array:
        """int32[N]: simulations that selected an action at each node."""
        return self.stats[..., -1, 0].astype(np.int32)

    @property
    def action_visits(self) -> jax.Array:
        """int32[N, A]: per-(node, action) visit counts (prior counts included; 0
        for illegal actions)."""
        return self.stats[..., :-1, 0].clip(0).astype(np.int32)

    @property
    def q_values(self) -> jax.Array:
        """float32[N, A]: per-(node, action) running mean of the return."""
        return self.stats[..., :-1, 1]

    @property
    def legal(self) -> jax.Array:
        """bool[N, A]: the legal actions (from the state that created the node)."""
        return self.stats[..., :-1, 0] >= 0

    @property
    def key_width(self) -> int:
        """``W``: the length of an observation key (1 for scalar keys)."""
        return self.branches.shape[-1] - 1

    @property
    def obs_keys(self) -> jax.Array:
        """int32[N, A, K] (scalar keys) or int32[N, A, K, W]: observation keys of
        each (node, action)'s children."""
        return self.branches[..., 0] if self.key_width == 1 else self.branches[..., :-1]

    @property
    def children(self) -> jax.Array:
        """int32[N, A, K]: child node indices, -1 = no child."""
        return self.branches[..., -1]

    @property
    def node_depth(self) -> jax.Array:
        """int32[N]: 0 at the root."""
        return self.links[..., 0]

    @property
    def parent(self) -> jax.Array:
        """int32[N]: -1 at the root and for unused nodes."""
        return self.links[..., 1]

    @property
    def parent_action(self) -> jax.Array:
        """int32[N]: the action that led to the node (-1 at the root)."""
        return self.links[..., 2]

    @property
    def parent_obs(self) -> jax.Array:
        """int32[N] (or int32[N, W]): the observation key that led to the node
        (-1 at the root)."""
        return self.links[..., 3] if self.key_width == 1 else self.links[..., 3:]

    @property
    def tree_full(self) -> jax.Array:
        """bool: some simulation met a full observation table or a full tree."""
        return (self.node_overflow + self.obs_overflow) > 0


def _stats_row(counts: jax.Array, values: jax.Array, legal: jax.Array) -> jax.Array:
    """float32[A+1, 2]: a new node's ``stats`` row (illegal actions: visits -1)."""
    v = jnp.where(legal, counts.astype(jnp.float32), -1.0)
    q = jnp.where(legal, values, 0.0)
    return jnp.concatenate([jnp.stack([v, q], -1), jnp.zeros((1, 2), jnp.float32)], 0)


@dataclasses.dataclass(frozen=True, eq=False)
class TreeSearchConfig:
    """Settings of a tree search (static: closed over by the planner's functions).

    Attributes:
      num_sims: simulations per ``plan`` call (> 0); also the node budget.
      max_depth: steps per simulation, tree plus rollout (> 0).
      discount: γ used by the search; ``None`` → the model's ``discount``.
      exploration_const: UCB1 constant ``c`` in ``Q + c sqrt(log(N + 1) / n)``;
        choose it on the scale of the returns.
      num_visits_init: initial visit count of every (node, action).
      value_init: initial Q-value of every (node, action).
      rollout_policy: ``(key, state) -> int32 action``; ``None`` → uniform over
        ``model.legal_actions(state)``.
      action_prior: ``None``; or a function ``state -> (counts[A], values[A])``
        giving the initial visit counts and Q-values of a new node's actions (they
        replace ``num_visits_init`` / ``value_init``; see
        :func:`preferred_actions_prior`); or a pair of arrays ``(counts[A],
        values[A])`` used for every node.
      max_obs: width ``K`` of the per-(node, action) observation tables; ``None``
        → the model's ``num_obs`` when it is known and at most 64, else 16.
      max_nodes: tree capacity; ``None`` → ``num_sims + 1`` (never overflows).
      reuse_tree: keep the subtree under the real action and observation for the
        next step (Silver & Veness's and pomdp-py's behaviour; :func:`reroot`)
        instead of searching a fresh tree; ``plan`` then adds ``num_sims``
        simulations to it. The planner state carries the tree.
    """

    num_sims: int
    max_depth: int
    discount: float | None = None
    exploration_const: float = math.sqrt(2.0)
    num_visits_init: int = 0
    value_init: float = 0.0
    rollout_policy: RolloutPolicy | None = None
    action_prior: Any = None
    max_obs: int | None = None
    max_nodes: int | None = None
    reuse_tree: bool = False

    def __post_init__(self):
        def pos_int(name, v):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

        pos_int("num_sims", self.num_sims)
        pos_int("max_depth", self.max_depth)
        if self.discount is not None and not (0.0 < float(self.discount) <= 1.0):
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not math.isfinite(float(self.exploration_const)) or float(self.exploration_const) < 0:
            raise ValueError(f"exploration_const must be a finite number >= 0, got {self.exploration_const}")
        if int(self.num_visits_init) < 0:
            raise ValueError(f"num_visits_init must be >= 0, got {self.num_visits_init}")
        if not math.isfinite(float(self.value_init)):
            raise ValueError(f"value_init must be finite, got {self.value_init}")
        if self.max_obs is not None:
            pos_int("max_obs", self.max_obs)
        if self.max_nodes is not None:
            pos_int("max_nodes", self.max_nodes)
        if self.rollout_policy is not None and not callable(self.rollout_policy):
            raise TypeError("rollout_policy must be a function (key, state) -> action")
        p = self.action_prior
        if p is not None and not callable(p):
            if not (isinstance(p, (tuple, list)) and len(p) == 2):
                raise TypeError("action_prior must be None, a function state -> (counts[A], "
                                "values[A]), or a pair of arrays (counts[A], values[A])")

    @property
    def capacity(self) -> int:
        """Nodes the tree holds: ``max_nodes``, else ``num_sims + 1`` (a fresh tree
        never overflows), or ``2 num_sims + 1`` with ``reuse_tree`` (a kept
        subtree of up to ``capacity - num_sims`` nodes plus one new node per
        simulation)."""
        if self.max_nodes is not None:
            return int(self.max_nodes)
        return (2 if self.reuse_tree else 1) * int(self.num_sims) + 1

    def gamma(self, model: Any) -> float:
        return float(model.discount if self.discount is None else self.discount)


def preferred_actions_prior(preferred: Callable[[Any], jax.Array], num_visits: int,
                            value: float, num_visits_init: int = 0,
                            value_init: float = 0.0) -> Callable[[Any], tuple]:
    """pomdp-py's ``ActionPrior`` as a function for :class:`TreeSearchConfig`.

    Args:
      preferred: ``state -> bool[A]``, the actions preferred in ``state``.
      num_visits, value: initial count and Q-value of a preferred action.
      num_visits_init, value_init: those of the other actions.

    Returns:
      ``state -> (int32[A] counts, float32[A] values)``.
    """

    def prior(state):
        m = jnp.asarray(preferred(state), bool)
        counts = jnp.where(m, int(num_visits), int(num_visits_init)).astype(jnp.int32)
        values = jnp.where(m, float(value), float(value_init)).astype(jnp.float32)
        return counts, values

    return prior


SEARCH_PRNG_IMPL = "philox4x32"


def search_key(key: jax.Array) -> jax.Array:
    """The key the search runs on: a Philox-4x32 key derived from ``key``.

    Why: on CPU, JAX lowers Threefry as a rolled loop of five rounds, which inside
    the search's inner loops costs about ten times the Philox lowering (measured
    0.56 vs 0.07 µs per split + two draws). The user's key (any implementation, or
    a raw ``uint32[2]``) is hashed once into a Philox key, so same key → same search.
    """
    bits = jax.random.bits(key, (2,), jnp.uint32)
    return jax.random.wrap_key_data(bits, impl=SEARCH_PRNG_IMPL)


# ----------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------
def check_tree_model(model: Any, planner: str) -> None:
    """Raise a clear error unless ``model`` gives what tree search needs.

    Needs discrete actions (a ``Box`` action spec is a ``TypeError``),
    ``num_actions`` (int > 0), ``discount`` and an ``obs_key(observation) ->
    int32`` scalar or vector that traces on the model's observations. Runs at
    trace time (shape evaluation only, no computation).
    """
    from pomdpjax.models.specs import Box, require_discrete

    if isinstance(getattr(model, "action_spec", None), Box):
        require_discrete(model, planner)                # a clear TypeError for Box actions
    na = getattr(model, "num_actions", None)
    if not isinstance(na, (int, np.integer)) or int(na) <= 0:
        raise TypeError(f"{planner}: model.num_actions must be a positive static int, got {na!r}")
    if not hasattr(model, "step") or not hasattr(model, "init_state"):
        raise TypeError(f"{planner}: model must provide step(key, state, action) and init_state(key)")

    try:
        k = _probe_key(model)
    except NotImplementedError as e:
        raise ValueError(f"{planner} branches on observation keys, but the model has no usable "
                         f"obs_key(observation) -> int32: {e}") from None
    if k.ndim > 1 or (k.ndim == 1 and k.shape[0] == 0) or not jnp.issubdtype(k.dtype, jnp.integer):
        raise ValueError(f"{planner}: model.obs_key(observation) must return an int32 scalar or "
                         f"int32[W] vector, got dtype {k.dtype} shape {k.shape}")


def _probe_key(model: Any) -> jax.ShapeDtypeStruct:
    """The shape and dtype of ``model.obs_key`` of a stepped observation (no computation)."""
    def probe(key):
        s = model.init_state(key)
        out = model.step(key, s, jnp.zeros((), jnp.int32))
        return model.obs_key(out.observation)

    return jax.eval_shape(probe, jax.random.key(0))


def obs_key_width(model: Any) -> int:
    """``W``: 1 for a model whose ``obs_key`` is a scalar, else the vector's length."""
    k = _probe_key(model)
    return 1 if k.ndim == 0 else int(k.shape[0])


def key_vector(key: Any) -> jax.Array:
    """An observation key as int32[W] (a scalar key becomes int32[1])."""
    return jnp.reshape(jnp.asarray(key, jnp.int32), (-1,))


def keys_equal(stored: jax.Array, key: Any) -> jax.Array:
    """bool[...]: which of ``stored`` (int32[..., W]) equal ``key`` (scalar or [W])."""
    return jnp.all(stored == key_vector(key), axis=-1)


def obs_width(cfg: TreeSearchConfig, model: Any) -> int:
    """Observation table width ``K`` (see :class:`TreeSearchConfig`)."""
    if cfg.max_obs is not None:
        return int(cfg.max_obs)
    n = getattr(model, "num_obs", None)
    if isinstance(n, (int, np.integer)) and 0 < int(n) <= 64:
        return int(n)
    return 16


def _prior(cfg: TreeSearchConfig, state: Any, num_actions: int,
           legal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Initial (counts int32[A], values float32[A]) of a new node; illegal actions
    get 0 and 0 (they are not part of the node, as in pomdp-py)."""
    p = cfg.action_prior
    if p is None:
        counts = jnp.full((num_actions,), int(cfg.num_visits_init), jnp.int32)
        values = jnp.full((num_actions,), float(cfg.value_init), jnp.float32)
    else:
        counts, values = p(state) if callable(p) else p
        counts = jnp.broadcast_to(jnp.asarray(counts, jnp.int32), (num_actions,))
        values = jnp.broadcast_to(jnp.asarray(values, jnp.float32), (num_actions,))
    return jnp.where(legal, counts, 0), jnp.where(legal, values, 0.0)


def _empty_arrays(n: int, a: int, k: int, w: int = 1) -> dict:
    """``stats``, ``branches`` and ``links`` of ``n`` unused nodes: every action
    illegal (visits -1), no children, no parent, depth 0.

    Each is one node's pattern broadcast to ``n`` rows. Written as a scatter into
    zeros (``zeros(...).at[..., 1].set(-1)``), XLA folded it into a literal of the
    whole array at compile time: Tag's ``int32[30001, 5, 30, 2]`` table (36 MB)
    took over 1 s to fold, once per copy in the program, and the literal was
    embedded in the executable."""
    stats = np.zeros((a + 1, 2), np.float32)
    stats[:a, 0] = -1.0
    return {"stats": jnp.broadcast_to(jnp.asarray(stats), (n, a + 1, 2)),
            "branches": jnp.broadcast_to(jnp.asarray([0] * w + [-1], jnp.int32), (n, a, k, w + 1)),
            "links": jnp.broadcast_to(jnp.asarray([0, -1, -1] + [-1] * w, jnp.int32), (n, 3 + w))}


# ----------------------------------------------------------------------------------
# construction
# ----------------------------------------------------------------------------------
def init_tree(cfg: TreeSearchConfig, model: Any, root_state: Any, extra: Any = ()) -> SearchTree:
    """An empty tree holding only the root (node 0).

    Args:
      cfg: the search settings.
      model: the planning model.
      root_state: a state drawn from the root belief; it gives the root's legal
        actions and action prior.
      extra: the initial ``extra`` of a search with a :class:`StepHook`
        (POMCP: :func:`pomdpjax.solvers.pomcp.empty_reservoirs`).
    """
    n, a, k = cfg.capacity, int(model.num_actions), obs_width(cfg, model)
    w = obs_key_width(model)
    legal0 = jnp.asarray(model.legal_actions(root_state), bool).reshape((a,))
    counts0, values0 = _prior(cfg, root_state, a, legal0)
    z = jnp.zeros((), jnp.int32)
    empty = _empty_arrays(n, a, k, w)
    return SearchTree(
        stats=empty["stats"].at[0].set(_stats_row(counts0, values0, legal0)),
        branches=empty["branches"], links=empty["links"],
        num_nodes=jnp.ones((), jnp.int32), num_sims=z, node_overflow=z, obs_overflow=z,
        extra=extra,
    )


#: Rows a :func:`reset_tree` step clears at once.
_RESET_ROWS = 256


def reset_tree(cfg: TreeSearchConfig, model: Any, tree: SearchTree, root_state: Any,
               extra: Any = ()) -> SearchTree:
    """``init_tree(cfg, model, root_state, extra)``, written over a searched
    ``tree`` of the same shapes: only its first ``num_nodes`` rows are cleared
    (the rows past ``num_nodes`` of a tree grown by :func:`simulate` are still
    empty), in blocks of ``_RESET_ROWS`` rows by ``dynamic_update_slice``, so
    under ``jit`` with ``tree`` donated the cost is that of the nodes used, not
    the capacity (a 1,000,001-node Tiger tree is 96 MB to write afresh)."""
    n = tree.capacity
    rows = min(_RESET_ROWS, n)
    empty = _empty_arrays(rows, tree.num_actions, tree.max_obs, tree.key_width)

    def clear(i, arrays):
        start = jnp.minimum(i * rows, n - rows)
        return tuple(jax.lax.dynamic_update_slice(x, e, (start,) + (0,) * (x.ndim - 1))
                     for x, e in zip(arrays, (empty["stats"], empty["branches"], empty["links"])))

    blocks = (tree.num_nodes + rows - 1) // rows
    stats, branches, links = jax.lax.fori_loop(
        0, blocks, clear, (tree.stats, tree.branches, tree.links))
    a = tree.num_actions
    legal0 = jnp.asarray(model.legal_actions(root_state), bool).reshape((a,))
    counts0, values0 = _prior(cfg, root_state, a, legal0)
    z = jnp.zeros((), jnp.int32)
    return SearchTree(stats=stats.at[0].set(_stats_row(counts0, values0, legal0)),
                      branches=branches, links=links, num_nodes=jnp.ones((), jnp.int32),
                      num_sims=z, node_overflow=z, obs_overflow=z, extra=extra)


def reroot(tree: SearchTree, action: jax.Array, obs_key: jax.Array,
           max_keep: int | None = None) -> tuple[SearchTree, jax.Array]:
    """The subtree under the root's child for ``(action, obs_key)``, as a tree of
    the same capacity with that child as its root (node 0).

    Nodes are allocated after their parents, so a node's index is above its
    parent's; the pass keeps that order. Each node's ancestor at depth one is
    found by pointer jumping along ``parent`` (one vectorised step per level), the
    descendants of the new root are compacted to the front in index order, and
    every index in ``parent`` and ``children`` is renumbered. Visit counts, Q-values,
    observation tables and legal actions are kept; depths drop by one;
    ``num_sims``, the overflow counts and ``extra`` (POMCP's reservoirs, which
    belong to the old root's depth-one nodes) start again at zero.

    Args:
      tree: a searched tree. action: int32 root action. obs_key: the observation's
        key (``model.obs_key(observation)``, int32 scalar or int32[W]).
      max_keep: keep at most this many nodes (static): the first ones in index
        order, which is a subtree because parents come first; the planners pass
        ``capacity - num_sims`` so that every step has room for a node per
        simulation. ``None``: all.

    Returns:
      ``(tree, found)``: ``found`` (bool) is False when the root had no child for
      ``(action, obs_key)``; the tree is then empty (no nodes) and must not be used.
    """
    n_cap = tree.capacity
    a = jnp.asarray(action, jnp.int32)
    kids = tree.children[0, a]
    match = (kids >= 0) & keys_equal(tree.branches[0, a, :, :-1], obs_key)
    found = match.any()
    new_root = jnp.where(found, kids[jnp.argmax(match)], -1)
    idx = jnp.arange(n_cap, dtype=jnp.int32)
    valid = idx < tree.num_nodes
    depth = tree.node_depth

    def deeper(anc):
        return valid & (depth[anc] > 1)

    anc = jax.lax.while_loop(lambda anc: jnp.any(deeper(anc)),
                             lambda anc: jnp.where(deeper(anc), tree.parent[anc], anc), idx)
    keep = valid & found & (anc == new_root)
    new_idx = jnp.cumsum(keep.astype(jnp.int32)) - 1                  # [N]
    if max_keep is not None:
        keep = keep & (new_idx < max(1, int(max_keep)))
    m = jnp.sum(keep.astype(jnp.int32))
    old = jnp.nonzero(keep, size=n_cap, fill_value=0)[0]              # slot j <- node old[j]
    ok = idx < m
    child_ok = ok & (idx > 0)

    def renum(x):
        # dropped nodes (beyond max_keep) become "no child"
        j = jnp.maximum(x, 0)
        return jnp.where((x >= 0) & keep[j], new_idx[j], -1)

    def take(x, fill):
        v = x[old]
        return jnp.where(ok.reshape((n_cap,) + (1,) * (v.ndim - 1)), v, fill)

    z = jnp.zeros((), jnp.int32)
    fresh = _empty_arrays(n_cap, tree.num_actions, tree.max_obs, tree.key_width)
    links = tree.links[old]
    links = jnp.concatenate([jnp.stack([links[:, 0] - 1, renum(links[:, 1]), links[:, 2]], -1),
                             links[:, 3:]], -1)
    branches = take(tree.branches, fresh["branches"][0])
    branches = jnp.concatenate([branches[..., :-1], renum(branches[..., -1:])], -1)
    new = dataclasses.replace(
        tree,
        stats=take(tree.stats, fresh["stats"][0]),
        links=jnp.where(child_ok[:, None], links, fresh["links"][0]),
        branches=branches,
        num_nodes=m.astype(jnp.int32), num_sims=z, node_overflow=z, obs_overflow=z,
        extra=jax.tree_util.tree_map(jnp.zeros_like, tree.extra),
    )
    return new, found


@pytree_dataclass
class KeptTree:
    """The planner state of a tree search with ``reuse_tree``: the subtree kept for
    the next step and whether there is one (False at the start and after an
    observation the tree never saw; the next search then starts a fresh tree).

    The kept tree holds no ``extra`` (``extra=()``): :func:`reroot` empties it
    anyway, and POMCP's planner state already carries the last search's
    reservoirs, so storing them here would only be a second copy.
    """

    tree: SearchTree
    valid: jax.Array

    @classmethod
    def of(cls, tree: SearchTree, valid: Any = True) -> "KeptTree":
        """``tree`` (without its ``extra``) as the state to continue from."""
        return cls(dataclasses.replace(tree, extra=()), jnp.asarray(valid, bool))

    @classmethod
    def subtree(cls, cfg: TreeSearchConfig, tree: SearchTree, action: jax.Array,
                obs_key: jax.Array) -> "KeptTree":
        """The subtree under ``(action, obs_key)`` (:func:`reroot`), at most
        ``capacity - num_sims`` nodes, so the next search has room for a node per
        simulation."""
        new, found = reroot(tree, action, obs_key, cfg.capacity - cfg.num_sims)
        return cls.of(new, found)

    def resume(self, fresh: SearchTree) -> SearchTree:
        """The tree the next search grows: the kept one (with ``fresh``'s
        ``extra``) when valid, else ``fresh``."""
        kept = dataclasses.replace(self.tree, extra=fresh.extra)
        return jax.tree_util.tree_map(lambda k, f: jnp.where(self.valid, k, f), kept, fresh)


# ----------------------------------------------------------------------------------
# the seams of a simulation: selection rule, leaf evaluation, per-step hook
# ----------------------------------------------------------------------------------
#: The rollout's draw: :func:`pomdpjax.policies.legal_uniform_action` (one uniform
#: number per draw, not A Gumbel draws), under the name tree-search code uses.
uniform_legal_action = legal_uniform_action

#: A selection rule: ``(u, row, depth) -> int32 action``. ``u`` is float32 in
#: [0, 1), a uniform draw of the rule's own (for tie-breaks); ``row`` is the
#: node's ``stats`` row, float32[A+1, 2] (rows 0..A-1: each action's visits and
#: Q, visits -1 = illegal; row A: the node's visits, 0); ``depth`` int32 (0 at the
#: root). It must return a legal action (visits >= 0).
SelectionRule = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

#: A leaf evaluation: ``(key, model, state, steps_left, gamma) -> float32``, an
#: estimate of the discounted return of the ``steps_left`` (int32, >= 1) steps
#: that follow ``state`` (a non-terminal leaf) in a simulation of horizon
#: ``max_depth``; ``gamma`` is the search's discount (a Python float).
LeafEvaluation = Callable[[jax.Array, Any, jax.Array, jax.Array, float], jax.Array]


def ucb1(exploration_const: float) -> SelectionRule:
    """UCB1, ``Q + c sqrt(log(N + 1) / n)`` over the legal actions, unvisited
    ones first, ties broken uniformly by ``u`` (one word, not a draw per action:
    measured, 15-18% of a batched Tiger or RockSample search went into
    ``uniform(key, (A,))``). The default rule of :func:`simulate`."""
    c = float(exploration_const)

    def select(u, row, depth):
        del depth
        n, q = row[:-1, 0], row[:-1, 1]
        legal = n >= 0
        bonus = c * jnp.sqrt(jnp.log(row[-1, 0] + 1.0) / jnp.maximum(n, 1.0))
        score = jnp.where(n > 0, q + bonus, jnp.inf)
        score = jnp.where(legal, score, -jnp.inf)
        cand = (score == score.max()) & legal
        cand = jnp.where(cand.any(), cand, jnp.ones_like(cand))
        return pick(u, cand)

    return select


def rollout_leaf(policy: RolloutPolicy | None = None) -> LeafEvaluation:
    """The leaf evaluation by one rollout of ``steps_left`` steps (:func:`rollout`)
    with ``policy(key, state) -> action`` (``None``: uniform over the legal
    actions; or a domain-knowledge policy). The default of :func:`simulate`, with
    the config's ``rollout_policy``."""

    def leaf(key, model, state, steps_left, gamma):
        return _rollout_n(key, model, state, steps_left, gamma, policy)

    return leaf


def value_leaf(value_fn: Callable[[Any, jax.Array], jax.Array]) -> LeafEvaluation:
    """The leaf evaluation by a value function ``value_fn(state, steps_left) ->
    float32`` (a learned or exact value; no rollout, no key)."""

    def leaf(key, model, state, steps_left, gamma):
        del key, model, gamma
        return jnp.asarray(value_fn(state, steps_left), jnp.float32).reshape(())

    return leaf


@pytree_dataclass
class TreeStep:
    """What one tree step of a simulation did, as a :class:`StepHook` sees it.

    Attributes (scalars): ``depth``, ``node``, ``action`` int32; ``slot`` int32,
    the slot of the observation in the (node, action) table (the matching one,
    else the first free one); ``found`` bool, the observation had a child there
    (the descent goes on); ``alloc`` bool, a new node is made in that slot;
    ``reward`` float32; ``done`` bool. ``next_state``: the state after the step.
    """

    depth: jax.Array
    node: jax.Array
    action: jax.Array
    slot: jax.Array
    found: jax.Array
    alloc: jax.Array
    reward: jax.Array
    done: jax.Array
    next_state: Any


@dataclasses.dataclass(frozen=True)
class StepHook:
    """Per-step extras of a simulation, kept in ``SearchTree.extra`` (POMCP's
    depth-one reservoirs are one: :mod:`pomdpjax.solvers.pomcp`).

    Attributes:
      init: ``root_state -> carry``, the hook's per-simulation carry (fixed shapes).
      step: ``(carry, TreeStep) -> carry``, after every tree step.
      finish: ``(key, extra, carry) -> extra``, at the end of the simulation: the
        tree's new ``extra`` from its old one and the carry; ``key`` is the
        hook's own.
    """

    init: Callable[[Any], Any]
    step: Callable[[Any, TreeStep], Any]
    finish: Callable[[jax.Array, Any, Any], Any]


# ----------------------------------------------------------------------------------
# one simulation: descent, leaf evaluation, backup, one new node
# ----------------------------------------------------------------------------------
#: Up to this many actions :func:`_at` reads ``x[i]`` by unrolled selects, not a
#: gather. (XLA's CPU backend hands small matrix products and masked sums to a
#: library call, which cost about 420 ns per simulation and lane of a batched
#: Tiger search, a quarter of its backup; the backup avoids both.)
_UNROLL = 64


def _returns_to_go(rewards: jax.Array, gamma: float) -> jax.Array:
    """float32[D]: ``G_d = sum_{t >= d} gamma^(t-d) rewards[t]`` for ``rewards``
    float32[D+1] (the last entry is the leaf's rollout value).

    By recursive doubling: after the round with offset ``s``, entry ``d`` holds the
    discounted sum of the ``2 s`` rewards from ``d`` (``G_d += gamma^s G_(d+s)``,
    zero past the end), so ``ceil(log2(D+1))`` whole-vector rounds. Why not the
    recurrence ``G_d = r_d + gamma G_(d+1)`` unrolled: XLA fused each of its ``D``
    outputs into a kernel of its own that recomputes the chain before it, so the
    code grew as ``D^2``; at depth 30 (RockSample) those kernels were 28% of the
    machine code of a batched POMCP search and about 2 of its 13 CPU seconds of
    compilation, at no gain in speed. A ``[D, D+1]`` matrix product is a library
    call (see ``_UNROLL``)."""
    n = rewards.shape[-1] - 1
    g, s = rewards, 1
    while s < n + 1:
        g = g + jnp.float32(float(gamma) ** s) * jnp.concatenate([g[s:], jnp.zeros((s,), g.dtype)])
        s *= 2
    return g[:n]


def _at(x: jax.Array, i: jax.Array) -> jax.Array:
    """``x[i]`` for x[A] and an int32 scalar ``i``: unrolled selects for small A
    (under ``vmap`` a dynamic index is a gather)."""
    a = x.shape[-1]
    if a > _UNROLL:
        return x[i]
    out = x[0]
    for j in range(1, a):
        out = jnp.where(i == j, x[j], out)
    return out


def _descend(cfg: TreeSearchConfig, model: Any, tree: SearchTree, key: jax.Array,
             root_state: Any, select: SelectionRule, hook: StepHook | None) -> dict:
    """The tree phase of a simulation (one ``lax.while_loop``): from the root,
    ``select`` an action, step the model, follow the child of the observation;
    stop at the first observation without a child, a terminal state or
    ``max_depth``. Returns the final carry: ``state`` (the leaf's), ``depth``
    (tree steps taken), ``stop`` (ended by termination), the path (``path_i``:
    (node, action) per step; ``path_f``: (reward, the action's visits and Q, the
    node's visits) per step, read from the row ``select`` saw, so the backup reads
    nothing), the new node's slot and key (``alloc*``), the overflow flags and the
    hook's ``extra``."""
    n_cap, depth = tree.capacity, int(cfg.max_depth)
    i32 = lambda v: jnp.asarray(v, jnp.int32)
    false = jnp.asarray(False)
    carry0 = dict(
        key=key, state=root_state, node=i32(0), depth=i32(0), in_tree=jnp.asarray(True),
        stop=jnp.asarray(model.is_terminal(root_state), bool),
        path_i=jnp.zeros((depth, 2), jnp.int32).at[:, 0].set(n_cap),
        path_f=jnp.zeros((depth + 1, 4), jnp.float32),
        alloc=false, alloc_slot=i32(0), alloc_key=jnp.zeros((tree.key_width,), jnp.int32),
        obs_full=false, node_full=false,
        extra=() if hook is None else hook.init(root_state))

    def cond(c):
        return c["in_tree"] & (~c["stop"]) & (c["depth"] < depth)

    def body(c):
        k, k_step = split_pair(c["key"])      # k_step: the model's alone
        node, d = c["node"], c["depth"]
        row = tree.stats[node]                  # one gather: [A+1, 2]
        a = jnp.asarray(select(key_uniform(k), row, d), jnp.int32)   # k: see "Keys"
        nqn = jnp.stack([_at(row[:-1, 0], a), _at(row[:-1, 1], a), row[-1, 0]])
        out = model.step(k_step, c["state"], a)
        done = jnp.asarray(out.done, bool)
        reward = jnp.asarray(out.reward, jnp.float32)
        okey = key_vector(model.obs_key(out.observation))       # [W]
        br = tree.branches[node, a]             # one gather: [K, W+1]
        kids = br[:, -1]
        used = kids >= 0
        match = used & jnp.all(br[:, :-1] == okey, axis=-1)
        found, free = match.any(), ~used
        has_free = free.any()
        slot = jnp.where(found, jnp.argmax(match), jnp.argmax(free)).astype(jnp.int32)
        branch = (~done) & (d + 1 < depth)
        go_down, new_leaf = branch & found, branch & ~found
        room = tree.num_nodes < n_cap
        can_alloc = new_leaf & has_free & room
        # one-hot writes, not scatters: under vmap ``d`` differs per lane, and a
        # select over the short path vectorises where a per-lane scatter does not
        at_d = jnp.arange(depth, dtype=jnp.int32) == d
        at_d1 = jnp.arange(depth + 1, dtype=jnp.int32) == d
        extra = c["extra"]
        if hook is not None:
            extra = hook.step(extra, TreeStep(d, node, a, slot, found, can_alloc, reward, done,
                                              out.next_state))
        return dict(
            key=k, state=out.next_state, depth=d + 1, stop=done,
            node=jnp.where(go_down, kids[slot], node), in_tree=go_down,
            path_i=jnp.where(at_d[:, None], jnp.stack([node, a]), c["path_i"]),
            path_f=jnp.where(at_d1[:, None], jnp.concatenate([reward[None], nqn]), c["path_f"]),
            alloc=can_alloc, alloc_slot=slot, alloc_key=okey,
            obs_full=new_leaf & ~has_free, node_full=new_leaf & has_free & ~room, extra=extra)

    return jax.lax.while_loop(cond, body, carry0)


def _backup(tree: SearchTree, c: dict, value: jax.Array, gamma: float) -> jax.Array:
    """The ``stats`` after backing up one simulation: its returns-to-go (the
    path's rewards and the leaf's ``value``) update each tree step's (visits, Q)
    and its node's visits, in one scatter of (visits, Q) pairs."""
    path_i, path_f, n_tree = c["path_i"], c["path_f"], c["depth"]
    depth, n_cap, a_cap = path_i.shape[0], tree.capacity, tree.num_actions
    at_leaf = jnp.arange(depth + 1, dtype=jnp.int32) == n_tree
    returns = _returns_to_go(path_f[:, 0] + jnp.where(at_leaf, value, 0.0), gamma)   # [D]
    idx = jnp.where(jnp.arange(depth) < n_tree, path_i[:, 0], n_cap)
    n_old, q_old, nodes_old = jnp.maximum(path_f[:depth, 1], 0.0), path_f[:depth, 2], path_f[:depth, 3]
    n_new = n_old + 1.0
    q_new = q_old + (returns - q_old) / n_new
    rows = jnp.concatenate([idx, idx])
    cols = jnp.concatenate([path_i[:, 1], jnp.full((depth,), a_cap, jnp.int32)])
    upd = jnp.concatenate([jnp.stack([n_new, q_new], -1),
                           jnp.stack([nodes_old + 1.0, jnp.zeros_like(nodes_old)], -1)])
    return tree.stats.at[rows, cols].set(upd, mode="drop")


def _add_node(cfg: TreeSearchConfig, model: Any, tree: SearchTree, c: dict,
              stats: jax.Array) -> SearchTree:
    """``tree`` with backed-up ``stats`` and the simulation's (at most one) new
    node: its ``stats`` row (prior counts and values over the leaf state's legal
    actions), ``links`` row and parent's ``branches`` entry; counters updated."""
    n_cap, a_cap, n_tree = tree.capacity, tree.num_actions, c["depth"]
    alloc, new = c["alloc"], tree.num_nodes
    parent, pa = c["path_i"][jnp.maximum(n_tree - 1, 0)]
    nidx = jnp.where(alloc, new, n_cap)
    pidx = jnp.where(alloc, parent, n_cap)
    legal = jnp.asarray(model.legal_actions(c["state"]), bool).reshape((a_cap,))
    counts0, values0 = _prior(cfg, c["state"], a_cap, legal)
    return dataclasses.replace(
        tree,
        stats=stats.at[nidx].set(_stats_row(counts0, values0, legal), mode="drop"),
        links=tree.links.at[nidx].set(jnp.concatenate(
            [jnp.stack([n_tree, parent, pa]).astype(jnp.int32), c["alloc_key"]]), mode="drop"),
        branches=tree.branches.at[pidx, pa, c["alloc_slot"]].set(
            jnp.concatenate([c["alloc_key"], new[None].astype(jnp.int32)]), mode="drop"),
        num_nodes=tree.num_nodes + alloc.astype(jnp.int32),
        num_sims=tree.num_sims + 1,
        node_overflow=tree.node_overflow + c["node_full"].astype(jnp.int32),
        obs_overflow=tree.obs_overflow + c["obs_full"].astype(jnp.int32))


def simulate(cfg: TreeSearchConfig, model: Any, tree: SearchTree, key: jax.Array,
             root_state: Any, select: SelectionRule | None = None,
             leaf: LeafEvaluation | None = None, hook: StepHook | None = None) -> SearchTree:
    """Run one simulation from ``root_state`` and return the updated tree.

    The descent (:func:`_descend`, UCB1 or ``select``) stops at the first
    observation without a child, a terminal state or ``max_depth``; ``leaf``
    estimates the return of the steps left (none: 0); the returns are backed up
    along the path; the new observation gets a node; ``hook`` (if any) updates
    ``tree.extra``.

    Args:
      cfg: the settings; model: the planning model; tree: the tree to grow.
      key: this simulation's key. root_state: the state it starts from.
      select: the selection rule; ``None``: ``ucb1(cfg.exploration_const)``.
      leaf: the leaf evaluation; ``None``: ``rollout_leaf(cfg.rollout_policy)``.
      hook: per-step extras (:class:`StepHook`); ``None``: none.
    """
    select = ucb1(cfg.exploration_const) if select is None else select
    leaf = rollout_leaf(cfg.rollout_policy) if leaf is None else leaf
    gamma = cfg.gamma(model)
    k_loop, k_leaf, k_hook = jax.random.split(key, 3)
    c = _descend(cfg, model, tree, k_loop, root_state, select, hook)
    # a terminal leaf, or one at max_depth, has no steps left and is worth 0
    steps_left = jnp.where(c["stop"], 0, int(cfg.max_depth) - c["depth"])
    value = jnp.where(steps_left > 0, leaf(k_leaf, model, c["state"], steps_left, gamma), 0.0)
    tree = _add_node(cfg, model, tree, c, _backup(tree, c, value, gamma))
    if hook is not None:
        tree = dataclasses.replace(tree, extra=hook.finish(k_hook, tree.extra, c["extra"]))
    return tree


def run_simulations(cfg: TreeSearchConfig, model: Any, tree: SearchTree, key: jax.Array,
                    sample_root: Callable[[jax.Array], Any], start: Any, count: int,
                    select: SelectionRule | None = None, leaf: LeafEvaluation | None = None,
                    hook: StepHook | None = None) -> SearchTree:
    """Simulations ``start .. start+count-1`` (``lax.fori_loop``; ``select``,
    ``leaf`` and ``hook`` as :func:`simulate`).

    Simulation ``i`` draws its root state with ``sample_root(k_i)`` and runs with
    ``k_i = fold_in(key, i)`` (split in two), so the result depends only on which
    simulations ran, not on the chunking.
    """

    def body(i, t):
        k = jax.random.fold_in(key, i)
        k_root, k_sim = split_pair(k)
        return simulate(cfg, model, t, k_sim, sample_root(k_root), select, leaf, hook)

    start = jnp.asarray(start, jnp.int32)
    return jax.lax.fori_loop(start, start + int(count), body, tree)


def best_action(tree: SearchTree) -> jax.Array:
    """int32: the legal root action of highest Q among those with visits (> 0 counts,
    priors included); any legal one when none has been visited."""
    q, n, legal = tree.q_values[0], tree.action_visits[0], tree.legal[0]
    ok = legal & (n > 0)
    ok = jnp.where(ok.any(), ok, legal)
    return jnp.argmax(jnp.where(ok, q, -jnp.inf)).astype(jnp.int32)


def root_info(tree: SearchTree) -> dict:
    """The info dict of a tree planner.

    Scalars (recorded per step by the runner): ``num_sims`` (int32),
    ``tree_full`` (bool), ``num_nodes`` (int32), ``obs_overflow`` and
    ``node_overflow`` (int32 counts of simulations). Arrays: ``visit_counts``
    (int32[A]), ``q_values`` (float32[A]) at the root, and the ``tree``.
    """
    return {
        "num_sims": tree.num_sims,
        "tree_full": tree.tree_full,
        "num_nodes": tree.num_nodes,
        "obs_overflow": tree.obs_overflow,
        "node_overflow": tree.node_overflow,
        "visit_counts": tree.action_visits[0],
        "q_values": tree.q_values[0],
        "tree": tree,
    }


# ----------------------------------------------------------------------------------
# rollouts (PO-rollout, and the rollout part of simulations)
# ----------------------------------------------------------------------------------
def rollout(key: jax.Array, model: Any, state: Any, steps: int, gamma: float,
            policy: RolloutPolicy | None = None) -> jax.Array:
    """float32 discounted return of at most ``steps`` rollout steps from ``state``
    (``steps`` may be traced); stops at a terminal state (a terminal ``state``
    gives 0). ``policy(key, state) -> action`` defaults to uniform over the legal
    actions."""
    return _rollout_n(key, model, state, steps, gamma, policy)


def _rollout_n(key, model, state, steps, gamma, policy):
    # model.step gets a key of its own; the default policy's draw reads the bits
    # of the carried key (see the module docstring, "Keys"); a user's policy gets
    # a key of its own, as it may draw from it with jax.random
    legal_uniform = policy is None

    def cond(c):
        return (~c[2]) & (c[3] < steps)

    def body(c):
        k, s, _, t, g, ret = c
        if legal_uniform:
            k, k_s = split_pair(k)
            a = pick(key_uniform(k), model.legal_actions(s))
        else:
            k, k_a, k_s = jax.random.split(k, 3)
            a = policy(k_a, s)
        out = model.step(k_s, s, jnp.asarray(a, jnp.int32))
        return (k, out.next_state, jnp.asarray(out.done, bool), t + 1, g * gamma,
                ret + g * jnp.asarray(out.reward, jnp.float32))

    c0 = (key, state, jnp.asarray(model.is_terminal(state), bool), jnp.zeros((), jnp.int32),
          jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32))
    return jax.lax.while_loop(cond, body, c0)[5]
