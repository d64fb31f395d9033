"""DESPOT / AR-DESPOT (Ye, Somani, Hsu & Lee, JAIR 2017) as a jit-compiled,
vmappable kernel on fixed-capacity arrays.

A *scenario* is a start state drawn from the belief plus a random stream of its
own: at depth ``t`` scenario ``k`` steps the model with the key
``fold_in(stream[k], t)``, so its trajectory under an action sequence is
deterministic. ``K`` scenarios span a DESPOT: belief nodes hold the scenarios that
reach them (a membership mask), an action splits a node's scenarios by their
observation into child nodes.

Every node ``b`` at depth ``d`` carries bounds on the regularised empirical value
``nu(b)`` (the value of the best policy tree below ``b`` over its scenarios, each
node of the tree costing ``lambda``), weighted by ``|Phi_b| / K`` and discounted by
``gamma^d``::

    l0(b)    (1/K) sum_{k in Phi_b} gamma^d V_pi0(k)      default policy's rollout
    rho(b,a) (1/K) sum_{k in Phi_b} gamma^d R(s_k, a) - lambda
    L(b)     max(l0(b), max_a rho(b, a) + sum_{b'} L(b'))
    U(b)     max(l0(b), max_a rho(b, a) + sum_{b'} U(b'));  a leaf: max(l0, U0 - lambda)

where ``U0`` is the upper-bound heuristic (:func:`upper_bound_fn`). Backups take
the max with the old lower and the min with the old upper value, so along the
search ``L`` never decreases and ``U`` never increases (as DESPOT's C++ code).

AR-DESPOT's anytime search runs *trials*: from the root, take the action of
largest upper bound and the child of largest weighted excess uncertainty
``WEU(b') = U(b') - L(b') - xi |Phi_b'|/K (U(root) - L(root))``; expand each leaf
met (step every scenario for every legal action, group them by observation, one
rollout per scenario for ``l0``); stop at ``max_depth`` or where ``WEU <= 0``;
back the bounds up along the path. Trials end after ``num_sims`` of them, when
the root's gap closes or when the next expansion does not fit the tree.

The search objective is the ``max_depth``-step discounted return (nodes at depth
``max_depth`` are leaves of value 0; rollouts stop there), as PO-UCT's. The action
returned is the root action of largest lower bound.

Layout (``N`` nodes, ``A`` actions, ``M`` children per (node, action), ``K``
scenarios) of a :class:`DespotTree`: ``members`` bool[N, K], ``count`` int32[N],
``depth`` / ``parent`` / ``parent_action`` int32[N], ``l0`` / ``lower`` / ``upper``
float32[N], ``expanded`` bool[N], ``legal`` bool[N, A], ``rho`` / ``q_lower`` /
``q_upper`` float32[N, A], ``children`` int32[N, A, M] (-1: none); the root's
scenario states (pytree, leading axis K) and stream keys. Node 0 is the root.

Example::

    import jax, pomdpjax as pj
    from pomdpjax.solvers.despot import despot
    tiger = pj.make("tiger")
    planner = despot(tiger, num_sims=200, max_depth=20, num_scenarios=100)
    action, _, info = jax.jit(lambda k, b: planner.plan(k, tiger, b, ()))(
        jax.random.key(0), pj.Histogram.from_model(tiger))
    info["lower"], info["upper"], info["q_lower"]
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.policies import Planner, belief_update
from pomdpjax.sampling import key_uniform, pick, split_pair
from pomdpjax.solvers.timed import check_time_budget
from pomdpjax.solvers.tree import check_tree_model, key_vector, search_key

__all__ = ["DespotConfig", "DespotTree", "despot", "despot_from_config", "despot_for_time",
           "despot_timed_from_config", "DespotTimedPlanner", "upper_bound_fn", "init_despot",
           "run_trials", "despot_action", "despot_info"]

UpperBound = Callable[[Any, jax.Array, jax.Array], jax.Array]
"""``(states, mask, steps_left) -> float32``: an upper bound on the summed
``steps_left``-step returns of the scenarios ``states`` (pytree, leading axis K)
selected by ``mask`` (bool[K]); undiscounted by depth, unweighted."""


@dataclasses.dataclass(frozen=True)
class DespotConfig:
    """DESPOT's settings (the registry's defaults are DESPOT's C++ ones).

    Attributes:
      num_sims: trials per ``plan`` call (> 0).
      max_depth: search depth D, the horizon of the objective (> 0).
      num_scenarios: K, sampled scenarios (> 0).
      regularization: lambda >= 0, the cost of each policy-tree node.
      xi: the gap fraction of the weighted excess uncertainty, in (0, 1].
      discount: gamma of the search; ``None``: the model's.
      upper_bound: ``"auto"`` (``"fib"`` for a tabular model, else ``"rmax"``),
        ``"fib"`` or ``"rmax"`` (see :func:`upper_bound_fn`); ignored when
        ``upper_value`` is given.
      upper_value: ``(state, steps_left) -> float32``, a user's per-scenario
        upper bound on the ``steps_left``-step return, or ``None``.
      r_max: the largest one-step reward for ``"rmax"``; ``None``: the model's
        (:func:`pomdpjax.solvers.scale.reward_range`).
      rollout_policy: ``(key, state) -> action`` of the default policy;
        ``None``: uniform over ``model.legal_actions(state)``.
      max_nodes: tree capacity in belief nodes (>= 2).
      max_obs: children per (node, action) M; ``None``: ``min(num_obs, K)`` for a
        model with ``num_obs`` <= 64, else ``min(16, K)``. Scenarios beyond the
        M-th distinct observation share the last child (counted in
        ``info["obs_overflow"]``).
    """

    num_sims: int = 100
    max_depth: int = 90
    num_scenarios: int = 500
    regularization: float = 0.01
    xi: float = 0.95
    discount: float | None = None
    upper_bound: str = "auto"
    upper_value: Callable | None = None
    r_max: float | None = None
    rollout_policy: Callable | None = None
    max_nodes: int = 4096
    max_obs: int | None = None

    def __post_init__(self):
        def bad(name, want, v):
            raise ValueError(f"DESPOT setting {name} must be {want}, got {v!r}")

        for name in ("num_sims", "max_depth", "num_scenarios"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                bad(name, "a positive integer", v)
        lam = self.regularization
        if not (isinstance(lam, (int, float, np.number)) and math.isfinite(lam) and lam >= 0):
            bad("regularization (lambda)", "a finite number >= 0", lam)
        if not (isinstance(self.xi, (int, float, np.number)) and 0 < self.xi <= 1):
            bad("xi", "in (0, 1]", self.xi)
        if self.discount is not None and not 0 < self.discount <= 1:
            bad("discount", "in (0, 1]", self.discount)
        if self.upper_bound not in ("auto", "fib", "rmax"):
            bad("upper_bound", "one of auto, fib, rmax", self.upper_bound)
        if isinstance(self.max_nodes, bool) or not isinstance(self.max_nodes, (int, np.integer)) \
                or self.max_nodes < 2:
            bad("max_nodes", "an integer >= 2", self.max_nodes)
        if self.max_obs is not None and (not isinstance(self.max_obs, (int, np.integer))
                                         or self.max_obs < 1):
            bad("max_obs", "a positive integer", self.max_obs)
        for name in ("upper_value", "rollout_policy"):
            v = getattr(self, name)
            if v is not None and not callable(v):
                bad(name, "a function", v)

    def gamma(self, model: Any) -> float:
        return float(model.discount if self.discount is None else self.discount)

    def width(self, model: Any) -> int:
        """M, children per (node, action)."""
        if self.max_obs is not None:
            return int(min(self.max_obs, self.num_scenarios))
        n = getattr(model, "num_obs", None)
        if isinstance(n, (int, np.integer)) and 0 < int(n) <= 64:
            return int(min(n, self.num_scenarios))
        return int(min(16, self.num_scenarios))


class DespotTree(NamedTuple):
    """The DESPOT arrays (layout in the module docstring) and counters
    ``num_nodes``, ``num_trials``, ``node_overflow`` (expansions refused for lack
    of room), ``obs_overflow`` (expansions that merged observations), int32."""

    members: jax.Array
    count: jax.Array
    depth: jax.Array
    parent: jax.Array
    parent_action: jax.Array
    l0: jax.Array
    lower: jax.Array
    upper: jax.Array
    expanded: jax.Array
    legal: jax.Array
    rho: jax.Array
    q_lower: jax.Array
    q_upper: jax.Array
    children: jax.Array
    root_states: Any
    streams: jax.Array
    num_nodes: jax.Array
    num_trials: jax.Array
    node_overflow: jax.Array
    obs_overflow: jax.Array


# ----------------------------------------------------------------------------------
# upper bounds
# ----------------------------------------------------------------------------------
def _horizon_sum(gamma: float, steps: jax.Array) -> jax.Array:
    """float32: ``sum_{t < steps} gamma^t``."""
    steps = jnp.asarray(steps, jnp.float32)
    if gamma == 1.0:
        return steps
    return (1.0 - jnp.float32(gamma) ** steps) / jnp.float32(1.0 - gamma)


def _state_index(model: Any, state: Any) -> jax.Array:
    if hasattr(model, "state_index"):
        return jnp.asarray(model.state_index(state), jnp.int32)
    s = jnp.asarray(state)
    if s.ndim != 0 or not jnp.issubdtype(s.dtype, jnp.integer):
        raise TypeError(f"upper_bound='fib' needs integer states or model.state_index(state), "
                        f"got states of shape {s.shape} dtype {s.dtype}")
    return s.astype(jnp.int32)


def upper_bound_fn(cfg: DespotConfig, model: Any) -> UpperBound:
    """The upper-bound heuristic ``U0`` of ``cfg`` for ``model`` (computed now, eagerly).

    - ``upper_value``: ``sum_k upper_value(s_k, h)`` over the selected scenarios.
    - ``"rmax"``: ``|Phi| R_max sum_{t<h} gamma^t``: a true bound on every
      scenario's h-step return when ``R_max`` is the largest reward (exact for
      tabular and small enumerable models, else estimated from random walks).
    - ``"fib"``: ``min(max_a sum_k Q_FIB[a, s_k], rmax)`` with the fast informed
      bound's vectors (:func:`pomdpjax.solvers.qmdp.fast_informed_bound`): an
      upper bound on the infinite-horizon value at the scenarios' empirical
      belief, used as the heuristic of the h-step objective (a bound on it when
      no reward after the horizon is negative). Needs a tabular model and integer
      states or ``model.state_index``.
    - ``"auto"``: ``"fib"`` when ``model.as_tabular()`` succeeds, else ``"rmax"``.
    """
    gamma = cfg.gamma(model)
    if cfg.upper_value is not None:
        fn = cfg.upper_value

        def user(states, mask, h):
            v = jax.vmap(lambda s: jnp.asarray(fn(s, h), jnp.float32))(states)
            return jnp.sum(jnp.where(mask, v, 0.0))

        return user
    r_max = cfg.r_max
    if r_max is None:
        from pomdpjax.solvers.scale import reward_range

        r_max = reward_range(model, jax.random.key(0))[1]
    r_max = float(r_max)

    def rmax(states, mask, h):
        return jnp.sum(mask).astype(jnp.float32) * r_max * _horizon_sum(gamma, h)

    kind = cfg.upper_bound
    if kind == "auto":
        try:
            model.as_tabular()
            kind = "fib"
        except Exception:  # noqa: BLE001 - no tabular export: the generic bound
            kind = "rmax"
    if kind == "rmax":
        return rmax
    from pomdpjax.solvers.qmdp import fast_informed_bound

    q = jnp.asarray(fast_informed_bound(model).policy.alphas, jnp.float32)       # [A, S]

    def fib(states, mask, h):
        idx = jax.vmap(lambda s: _state_index(model, s))(states)
        v = jnp.max(jnp.sum(jnp.where(mask[None], q[:, idx], 0.0), axis=1))
        return jnp.minimum(v, rmax(states, mask, h))

    return fib


# ----------------------------------------------------------------------------------
# scenarios
# ----------------------------------------------------------------------------------
def _step(model: Any, stream: jax.Array, depth: jax.Array, state: Any, action: jax.Array):
    """One scenario step at ``depth``: ``model.step`` on the stream's key there."""
    k_step, _ = split_pair(jax.random.fold_in(stream, depth))
    return model.step(k_step, state, jnp.asarray(action, jnp.int32))


def _policy_action(cfg: DespotConfig, model: Any, stream, depth, state) -> jax.Array:
    _, k_act = split_pair(jax.random.fold_in(stream, depth))
    if cfg.rollout_policy is None:
        return pick(key_uniform(k_act), model.legal_actions(state))
    return jnp.asarray(cfg.rollout_policy(k_act, state), jnp.int32)


def _rollout(cfg: DespotConfig, model: Any, gamma: float, stream, state, start, steps):
    """float32: the default policy's return from ``state`` at depth ``start`` over
    at most ``steps`` steps on the scenario's stream (0 from a terminal state)."""
    def cond(c):
        return (~c[1]) & (c[2] < steps)

    def body(c):
        s, _, t, g, ret = c
        a = _policy_action(cfg, model, stream, start + t, s)
        out = _step(model, stream, start + t, s, a)
        return (out.next_state, jnp.asarray(out.done, bool), t + 1, g * gamma,
                ret + g * jnp.asarray(out.reward, jnp.float32))

    c0 = (state, jnp.asarray(model.is_terminal(state), bool), jnp.zeros((), jnp.int32),
          jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32))
    return jax.lax.while_loop(cond, body, c0)[4]


def _group(keys: jax.Array, alive: jax.Array, width: int) -> tuple:
    """Scenarios grouped by observation: ``(slot int32[K], groups int32, merged
    bool)``; ``slot`` is the group (first-seen order, -1 for the dead), groups past
    the ``width``-th share the last slot (``merged``)."""
    k = keys.shape[0]
    same = jnp.all(keys[:, None, :] == keys[None, :, :], axis=-1) & alive[None, :]
    first = jnp.argmax(same, axis=1)
    leader = alive & (first == jnp.arange(k))
    rank = jnp.cumsum(leader.astype(jnp.int32)) - 1
    slot = jnp.where(alive, jnp.minimum(rank[first], width - 1), -1)
    n = jnp.sum(leader.astype(jnp.int32))
    return slot, jnp.minimum(n, width), n > width


# ----------------------------------------------------------------------------------
# the tree
# ----------------------------------------------------------------------------------
def _legal(model: Any, states: Any, mask: jax.Array) -> jax.Array:
    """bool[A]: the actions legal in every member scenario (any member's, if none)."""
    each = jax.vmap(model.legal_actions)(states)                      # [K, A]
    every = jnp.all(jnp.where(mask[:, None], each, True), axis=0)
    some = jnp.any(each & mask[:, None], axis=0)
    return jnp.where(every.any(), every, some)


def init_despot(cfg: DespotConfig, model: Any, key: jax.Array, sample: Callable,
                upper: UpperBound) -> DespotTree:
    """A tree holding the root alone: ``K`` scenarios (start states ``sample(k)``
    on keys split from ``key``, streams folded from it), their rollouts and bound."""
    n, a, m, k = cfg.max_nodes, model.num_actions, cfg.width(model), cfg.num_scenarios
    gamma, depth = cfg.gamma(model), cfg.max_depth
    k = int(k)
    k_init, k_streams = jax.random.split(search_key(key))
    states = jax.vmap(sample)(jax.random.split(k_init, k))
    streams = jax.vmap(lambda i: jax.random.fold_in(k_streams, i))(jnp.arange(k))
    alive = ~jax.vmap(lambda s: jnp.asarray(model.is_terminal(s), bool))(states)
    vals = jax.vmap(lambda st, s: _rollout(cfg, model, gamma, st, s, 0, depth))(streams, states)
    l0 = jnp.sum(jnp.where(alive, vals, 0.0)) / k
    u0 = upper(states, alive, jnp.int32(depth)) / k - cfg.regularization
    f32 = lambda v, shape: jnp.full(shape, v, jnp.float32)   # noqa: E731
    i32 = lambda v, shape: jnp.full(shape, v, jnp.int32)     # noqa: E731
    return DespotTree(
        members=jnp.zeros((n, k), bool).at[0].set(alive), count=i32(0, n).at[0].set(alive.sum()),
        depth=i32(0, n), parent=i32(-1, n), parent_action=i32(-1, n),
        l0=f32(0.0, n).at[0].set(l0), lower=f32(0.0, n).at[0].set(l0),
        upper=f32(0.0, n).at[0].set(jnp.maximum(u0, l0)), expanded=jnp.zeros((n,), bool),
        legal=jnp.zeros((n, a), bool), rho=f32(0.0, (n, a)), q_lower=f32(-jnp.inf, (n, a)),
        q_upper=f32(-jnp.inf, (n, a)), children=i32(-1, (n, a, m)), root_states=states,
        streams=streams, num_nodes=jnp.int32(1), num_trials=jnp.int32(0),
        node_overflow=jnp.int32(0), obs_overflow=jnp.int32(0))


def _rollouts(cfg, model, gamma, streams, states, alive, start, steps) -> jax.Array:
    """float32[A, K]: the default policy's return of every alive (action,
    scenario) pair (0 for the others). The alive pairs are packed first and
    rolled out K at a time, so a node with few scenarios pays for few rollouts."""
    a_n, k = alive.shape
    flat = jax.tree_util.tree_map(lambda x: x.reshape((a_n * k,) + x.shape[2:]), states)
    order = jnp.argsort(~alive.reshape(-1), stable=True).astype(jnp.int32)
    n = jnp.sum(alive.astype(jnp.int32))

    def body(c):
        i, vals = c
        # the last chunk's start is clamped to fit: it redoes some packed pairs,
        # with the same streams, so the same values
        idx = jax.lax.dynamic_slice(order, (i * k,), (k,))
        st = jax.tree_util.tree_map(lambda x: x[idx], flat)
        v = jax.vmap(lambda r, s: _rollout(cfg, model, gamma, r, s, start, steps))(
            streams[idx % k], st)
        return i + 1, vals.at[idx].set(v)

    vals = jax.lax.while_loop(lambda c: c[0] * k < n, body,
                              (jnp.int32(0), jnp.zeros((a_n * k,), jnp.float32)))[1]
    return jnp.where(alive, vals.reshape(a_n, k), 0.0)


def _children(cfg, model, gamma, upper, tree, b, states, legal):
    """Every legal action's step of node ``b``'s scenarios: ``(rho[A], members[A,
    M, K], l0[A, M], u0[A, M], exists[A, M], merged bool)``, bounds weighted and
    discounted."""
    a_n, m, k = model.num_actions, tree.children.shape[2], tree.members.shape[1]
    d, mem = tree.depth[b], tree.members[b]
    steps_left = cfg.max_depth - d - 1
    disc = jnp.float32(gamma) ** d.astype(jnp.float32)

    def per_action(a):
        out = jax.vmap(lambda st, s: _step(model, st, d, s, a))(tree.streams, states)
        rsum = jnp.sum(jnp.where(mem, jnp.asarray(out.reward, jnp.float32), 0.0))
        alive = mem & ~jnp.asarray(out.done, bool) & legal[a]
        keys = jax.vmap(lambda o: key_vector(model.obs_key(o)))(out.observation)
        slot, groups, merged = _group(keys, alive, m)
        return out.next_state, rsum, alive, slot, groups, merged

    nxt, rsum, alive, slot, groups, merged = jax.vmap(per_action)(jnp.arange(a_n, dtype=jnp.int32))
    kids = slot[:, None, :] == jnp.arange(m)[None, :, None]                 # [A, M, K]
    vals = _rollouts(cfg, model, gamma, tree.streams, nxt, alive, d + 1, steps_left)
    l0 = jnp.sum(jnp.where(kids, vals[:, None, :], 0.0), axis=2)
    u0 = jax.vmap(lambda s, km: jax.vmap(lambda x: upper(s, x, steps_left))(km))(nxt, kids)
    rho = disc * rsum / k - cfg.regularization
    w = disc * jnp.float32(gamma) / k
    exists = jnp.arange(m)[None, :] < groups[:, None]
    return rho, kids, w * l0, w * u0, exists & legal[:, None], jnp.any(merged & legal)


def _expand(cfg, model, gamma, upper, tree: DespotTree, b, states) -> tuple[DespotTree, jax.Array]:
    """Expand leaf ``b`` (scenario states ``states`` at ``b``): its children for
    every legal action, their bounds, and ``b``'s bounds. Returns ``(tree, ok)``;
    when the children do not fit the tree nothing changes but ``node_overflow``."""
    n, a_n, m = tree.members.shape[0], model.num_actions, tree.children.shape[2]
    legal = _legal(model, states, tree.members[b])
    rho, kids, l0, u0, exists, merged = _children(cfg, model, gamma, upper, tree, b, states, legal)
    flat = exists.reshape(-1)
    need = jnp.sum(flat.astype(jnp.int32))
    ok = tree.num_nodes + need <= n
    ids = jnp.where(flat & ok, tree.num_nodes + jnp.cumsum(flat) - 1, n)     # n: dropped
    leaf_depth = tree.depth[b] + 1
    at_end = leaf_depth >= cfg.max_depth
    l0 = jnp.where(at_end, 0.0, l0)
    up = jnp.where(at_end, l0, jnp.maximum(u0 - cfg.regularization, l0))
    cnt = jnp.sum(kids, axis=-1).astype(jnp.int32)
    q_lower = jnp.where(legal, rho + jnp.sum(jnp.where(exists, l0, 0.0), axis=1), -jnp.inf)
    q_upper = jnp.where(legal, rho + jnp.sum(jnp.where(exists, up, 0.0), axis=1), -jnp.inf)
    put = lambda arr, v: arr.at[ids].set(v.reshape((a_n * m,) + arr.shape[1:]), mode="drop")  # noqa: E731
    row = lambda arr, v: arr.at[b].set(jnp.where(ok, v, arr[b]))                               # noqa: E731
    actions = jnp.broadcast_to(jnp.arange(a_n, dtype=jnp.int32)[:, None], (a_n, m))
    tree = tree._replace(
        members=put(tree.members, kids), count=put(tree.count, cnt),
        depth=put(tree.depth, jnp.broadcast_to(leaf_depth, (a_n, m))),
        parent=put(tree.parent, jnp.broadcast_to(b, (a_n, m))),
        parent_action=put(tree.parent_action, actions), l0=put(tree.l0, l0),
        lower=put(tree.lower, l0), upper=put(tree.upper, up),
        expanded=row(tree.expanded, True), legal=row(tree.legal, legal),
        rho=row(tree.rho, rho), q_lower=row(tree.q_lower, q_lower),
        q_upper=row(tree.q_upper, q_upper),
        children=row(tree.children, jnp.where(exists, ids.reshape(a_n, m), -1)),
        num_nodes=tree.num_nodes + jnp.where(ok, need, 0),
        obs_overflow=tree.obs_overflow + (ok & merged),
        node_overflow=tree.node_overflow + ~ok)
    return _node_bounds(tree, b), ok


def _node_bounds(tree: DespotTree, b) -> DespotTree:
    """Node ``b``'s bounds from its action rows (monotone: max / min with the old)."""
    done = tree.expanded[b]
    lo = jnp.where(done, jnp.maximum(tree.lower[b], jnp.max(tree.q_lower[b])), tree.lower[b])
    hi = jnp.minimum(tree.upper[b], jnp.maximum(tree.l0[b], jnp.max(tree.q_upper[b])))
    hi = jnp.where(done, hi, tree.upper[b])
    return tree._replace(lower=tree.lower.at[b].set(lo), upper=tree.upper.at[b].set(hi))


def _backup(tree: DespotTree, b) -> DespotTree:
    """Back the bounds up from node ``b`` to the root (one ``while_loop``)."""
    def body(c):
        t, node = c
        p, a = t.parent[node], t.parent_action[node]
        kids = t.children[p, a]
        has = kids >= 0
        safe = jnp.where(has, kids, 0)
        ql = t.rho[p, a] + jnp.sum(jnp.where(has, t.lower[safe], 0.0))
        qu = t.rho[p, a] + jnp.sum(jnp.where(has, t.upper[safe], 0.0))
        t = t._replace(q_lower=t.q_lower.at[p, a].max(ql), q_upper=t.q_upper.at[p, a].min(qu))
        return _node_bounds(t, p), p

    return jax.lax.while_loop(lambda c: c[1] > 0, body, (tree, jnp.asarray(b, jnp.int32)))[0]


# ----------------------------------------------------------------------------------
# trials
# ----------------------------------------------------------------------------------
def _weu(cfg: DespotConfig, tree: DespotTree, nodes: jax.Array) -> jax.Array:
    """float32[...]: weighted excess uncertainty of ``nodes``."""
    root_gap = tree.upper[0] - tree.lower[0]
    w = tree.count[nodes].astype(jnp.float32) / tree.members.shape[1]
    return tree.upper[nodes] - tree.lower[nodes] - cfg.xi * w * root_gap


def _descend(cfg, model, tree: DespotTree, c: tuple) -> tuple:
    """Follow (largest upper bound, largest WEU) through expanded nodes from the
    trial's node; stops at a leaf (still active: to expand) or ends the trial."""
    def cond(c):
        b, _, _, active = c
        return active & tree.expanded[b]

    def body(c):
        b, states, d, _ = c
        a = jnp.argmax(jnp.where(tree.legal[b], tree.q_upper[b], -jnp.inf)).astype(jnp.int32)
        kids = tree.children[b, a]
        has = kids >= 0
        weu = jnp.where(has, _weu(cfg, tree, jnp.where(has, kids, 0)), -jnp.inf)
        nxt = kids[jnp.argmax(weu)]
        ok = (tree.upper[b] - tree.lower[b] > 0) & has.any()
        stepped = jax.vmap(lambda st, s: _step(model, st, d, s, a).next_state)(tree.streams, states)
        states = jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), stepped, states)
        b2, d2 = jnp.where(ok, nxt, b), jnp.where(ok, d + 1, d)
        active = ok & (d2 < cfg.max_depth) & (_weu(cfg, tree, b2) > 0)
        return b2, states, d2, active

    return jax.lax.while_loop(cond, body, c)


def _trial(cfg, model, gamma, upper, tree: DespotTree) -> DespotTree:
    """One AR-DESPOT trial from the root (descend, expand each leaf met, back up)."""
    def cond(c):
        return c[1][3]

    def body(c):
        t, trial = c
        trial = _descend(cfg, model, t, trial)
        b, states, d, active = trial
        t, ok = jax.lax.cond(active, lambda t: _expand(cfg, model, gamma, upper, t, b, states),
                             lambda t: (t, jnp.asarray(True)), t)
        return t, (b, states, d, active & ok)

    start = (jnp.int32(0), tree.root_states, jnp.int32(0), jnp.asarray(True))
    tree, (b, _, _, _) = jax.lax.while_loop(cond, body, (tree, start))
    tree = _backup(tree, b)
    return tree._replace(num_trials=tree.num_trials + 1)


def run_trials(cfg: DespotConfig, model: Any, tree: DespotTree, upper: UpperBound,
               max_trials: Any) -> DespotTree:
    """Trials until ``tree.num_trials`` reaches ``max_trials`` (int, may be
    traced), the root's gap closes, a trial expands nothing (the next would be
    the same) or an expansion did not fit (one ``lax.while_loop``). The first
    trial expands the root whatever its gap."""
    gamma = cfg.gamma(model)

    def cond(c):
        t, grew = c
        gap = t.upper[0] - t.lower[0]
        open_ = (gap > 1e-6 * (1.0 + jnp.abs(t.upper[0]))) | ~t.expanded[0]
        return grew & (t.num_trials < max_trials) & open_ & (t.node_overflow == 0)

    def body(c):
        t, _ = c
        t2 = _trial(cfg, model, gamma, upper, t)
        # a trial that expands nothing changes nothing: the next would repeat it
        return t2, t2.num_nodes > t.num_nodes

    return jax.lax.while_loop(cond, body, (tree, jnp.asarray(True)))[0]


def despot_action(tree: DespotTree) -> jax.Array:
    """int32: the legal root action of largest lower bound (any legal one when
    the root was never expanded)."""
    return jnp.argmax(jnp.where(tree.legal[0], tree.q_lower[0], -jnp.inf)).astype(jnp.int32)


def despot_info(tree: DespotTree) -> dict:
    """Scalars ``num_sims`` (trials run), ``num_nodes``, ``tree_full`` (an
    expansion was refused), ``node_overflow``, ``obs_overflow``, ``lower`` and
    ``upper`` (the root's bounds); arrays ``q_lower`` / ``q_upper`` float32[A]
    (the root's action bounds) and the ``tree``."""
    return {"num_sims": tree.num_trials, "num_nodes": tree.num_nodes,
            "tree_full": tree.node_overflow > 0, "node_overflow": tree.node_overflow,
            "obs_overflow": tree.obs_overflow, "lower": tree.lower[0], "upper": tree.upper[0],
            "q_lower": tree.q_lower[0], "q_upper": tree.q_upper[0], "tree": tree}


# ----------------------------------------------------------------------------------
# planners
# ----------------------------------------------------------------------------------
def _check_belief(belief: Any) -> None:
    if not callable(getattr(belief, "sample", None)):
        raise TypeError(f"DESPOT needs a belief with sample(key) -> state, got "
                        f"{type(belief).__name__}")


def despot_from_config(cfg: DespotConfig, model: Any, name: str = "despot") -> Planner:
    """A DESPOT :class:`~pomdpjax.policies.Planner` (pure, jit-able, vmappable).

    ``model`` sets up the upper bound (:func:`upper_bound_fn`, eagerly);
    ``plan(key, model, belief, state) -> (action, (), info)`` searches a fresh
    tree of ``cfg.num_sims`` trials (info: :func:`despot_info`); ``update`` is
    the belief's own. Same key, same tree and action.
    """
    upper = upper_bound_fn(cfg, model)

    def plan(key, model, belief, state):
        check_tree_model(model, "DESPOT")
        _check_belief(belief)
        tree = init_despot(cfg, model, key, belief.sample, upper)
        tree = run_trials(cfg, model, tree, upper, cfg.num_sims)
        return despot_action(tree), state, despot_info(tree)

    return Planner(lambda key, model, belief: (), plan, belief_update, name)


def despot(model: Any, **settings: Any) -> Planner:
    """DESPOT for ``model`` with :class:`DespotConfig`'s settings (its defaults
    otherwise): ``despot(tiger, num_sims=200, max_depth=20)``."""
    return despot_from_config(DespotConfig(**settings), model)


@dataclasses.dataclass(frozen=True, eq=False)
class DespotTimedPlanner:
    """DESPOT planning ``time_limit_s`` seconds per ``plan`` call (host side).

    ``plan`` builds the root and runs trials in jitted chunks of
    ``chunk_trials``, reading the clock between chunks, until the time passes,
    ``cfg.num_sims`` trials ran or the search stops on its own (gap closed, tree
    full). The kernels are compiled ahead of the clock, once per structure of
    ``(key, model, belief)``. ``init`` and ``update`` are the count planner's;
    ``info`` is :func:`despot_info`'s plus ``elapsed_s``. Not jit-able.
    """

    cfg: DespotConfig
    upper: UpperBound
    time_limit_s: float
    chunk_trials: int = 8
    name: str = "despot"
    _kernels: dict = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        check_time_budget(self.time_limit_s)
        c = self.chunk_trials
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c <= 0:
            raise ValueError(f"chunk_trials must be a positive integer, got {c!r}")

    def init(self, key, model, belief):
        return ()

    def _compiled(self, key, model, belief) -> tuple:
        from pomdpjax.solvers.timed import _structure_key

        sk = _structure_key(key, model, belief)
        if sk not in self._kernels:
            cfg, upper = self.cfg, self.upper
            start = jax.jit(lambda k, m, b: init_despot(cfg, m, k, b.sample, upper))
            tree = jax.eval_shape(start, key, model, belief)
            grow = jax.jit(lambda t, m, n: run_trials(cfg, m, t, upper, n), donate_argnums=0)
            finish = jax.jit(lambda t: (despot_action(t), despot_info(t)))
            self._kernels[sk] = (start.lower(key, model, belief).compile(),
                                 grow.lower(tree, model, jnp.int32(0)).compile(),
                                 finish.lower(tree).compile())
        return self._kernels[sk]

    def plan(self, key, model, belief, state, time_limit_s: float | None = None) -> tuple:
        check_tree_model(model, "DESPOT")
        _check_belief(belief)
        limit = self.time_limit_s if time_limit_s is None else float(time_limit_s)
        start, grow, finish = self._compiled(key, model, belief)
        t0 = time.perf_counter()
        tree = start(key, model, belief)
        target = 0
        while target < self.cfg.num_sims:
            target = min(target + self.chunk_trials, self.cfg.num_sims)
            tree = grow(tree, model, np.int32(target))
            if int(tree.num_trials) < target or time.perf_counter() - t0 >= limit:
                break
        action, info = finish(tree)
        info = dict(info, elapsed_s=time.perf_counter() - t0)
        return action, state, info

    def update(self, key, model, belief, state, action, observation):
        if "update" not in self._kernels:
            self._kernels["update"] = jax.jit(belief_update)
        return self._kernels["update"](key, model, belief, state, action, observation)


def despot_timed_from_config(cfg: DespotConfig, model: Any, time_limit_s: float,
                             chunk_trials: int = 8) -> DespotTimedPlanner:
    """A :class:`DespotTimedPlanner` (``cfg.num_sims`` caps a call's trials)."""
    return DespotTimedPlanner(cfg, upper_bound_fn(cfg, model), time_limit_s, chunk_trials)


def despot_for_time(model: Any, time_limit_s: float, chunk_trials: int = 8,
                    max_trials: int = 1_000_000, **settings: Any) -> DespotTimedPlanner:
    """DESPOT by wall-clock budget with :class:`DespotConfig`'s ``settings``
    (``num_sims`` is ``max_trials``)."""
    cfg = DespotConfig(num_sims=max_trials, **settings)
    return despot_timed_from_config(cfg, model, time_limit_s, chunk_trials)
