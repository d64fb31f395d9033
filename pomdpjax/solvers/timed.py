"""Tree search by wall-clock budget, compiled once (host side).

A :class:`TimedSearch` grows one tree in chunks of ``chunk_sims`` simulations
and checks the clock between chunks (outside jit). Its two kernels, the new tree
and one chunk, are compiled on the first call for a (model, belief) structure
and reused on every later call with the same structure: the cache key is the
treedef of ``(model, belief)`` (static fields included) and the shapes and
dtypes of their leaves, so a new belief of the same kind (the next step's) runs
the compiled kernels, and a model with other static settings compiles its own.
The settings (:class:`~pomdpjax.solvers.tree.TreeSearchConfig`, the seams, the
chunk size) are fixed when the search is built.

A :class:`TimedPlanner` is a planner built on one: ``init`` and ``update`` as a
:class:`pomdpjax.policies.Planner`'s (pure, jit-able), ``plan`` host side by the
clock. :func:`pomdpjax.solvers.pouct.pouct_for_time` and
:func:`pomdpjax.solvers.pomcp.pomcp_for_time` build them::

    planner = pouct_for_time(0.05, max_depth=10, exploration_const=50.0)
    state = planner.init(key, model, belief)
    action, state, info = planner.plan(key, model, belief, state)   # ~0.05 s
    belief, state = planner.update(key, model, belief, state, action, observation)

Simulation ``i`` uses ``fold_in(key, i)`` as in :func:`~pomdpjax.solvers.tree.run_simulations`,
so the tree equals the one ``plan`` of a count-budget planner grows with the
same key and the same number of simulations.

The clock covers the whole ``plan`` call (the new tree included, compilation on
a first call excluded): a chunk is started while less than ``time_limit_s`` has
passed, so a call overruns the budget by at most one chunk and the final
bookkeeping.

One tree buffer per structure: a later call clears the last call's tree in place
(:func:`~pomdpjax.solvers.tree.reset_tree`, donated: the cost of the nodes it
used, not of the capacity; a fresh 1,000,001-node tree is 96 MB to write). So the
tree a call returns (``info["tree"]``) is valid until the next call with the same
structure; copy what must outlive it (``jax.tree_util.tree_map(jnp.copy, tree)``).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.tree import (LeafEvaluation, SearchTree, SelectionRule, StepHook,
                                   TreeSearchConfig, best_action, init_tree, reset_tree,
                                   root_info, run_simulations, search_key)

__all__ = ["TimedSearch", "TimedPlanner", "cached_planner", "check_time_budget"]


def check_time_budget(seconds: Any, name: str = "time_limit_s") -> None:
    """A timed planner's budget: a positive int or float (not a bool); else a
    ``ValueError`` naming ``name``."""
    if (isinstance(seconds, bool) or not isinstance(seconds, (int, float, np.floating))
            or not seconds > 0):
        raise ValueError(f"{name} must be a positive number of seconds, got {seconds!r}")


def _structure_key(*trees: Any) -> tuple:
    """Hashable: the treedef of ``trees`` and the shape and dtype of each leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(trees)
    return treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves)


@dataclasses.dataclass(frozen=True, eq=False)
class TimedSearch:
    """One tree grown by wall-clock budget; kernels compiled once per structure.

    Attributes:
      cfg: the settings; ``cfg.num_sims`` caps the simulations of one call (and
        sets the tree's capacity, ``num_sims + 1`` unless ``max_nodes``).
      chunk_sims: simulations between clock checks (> 0; capped at ``num_sims``).
      extra: ``(cfg, model, belief, root_state) -> extra``, the new tree's
        ``extra`` for a search with a ``hook``; ``None``: ``()``.
      select, leaf, hook: the seams of
        :func:`~pomdpjax.solvers.tree.simulate` (``None``: its defaults).
    """

    cfg: TreeSearchConfig
    chunk_sims: int = 256
    extra: Callable[..., Any] | None = None
    select: SelectionRule | None = None
    leaf: LeafEvaluation | None = None
    hook: StepHook | None = None
    _kernels: dict = dataclasses.field(default_factory=dict, repr=False)
    _last: dict = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        c = self.chunk_sims
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or int(c) <= 0:
            raise ValueError(f"chunk_sims must be a positive integer, got {c!r}")

    @property
    def chunk(self) -> int:
        return min(int(self.chunk_sims), int(self.cfg.num_sims))

    def kernels(self, key: jax.Array, model: Any, belief: Any) -> tuple:
        """``(start, restart, grow)``, compiled for the structure of ``(key,
        model, belief)`` on the first call and cached: ``start(key, model,
        belief) -> (tree, sims_key)``; ``restart(tree, key, model, belief)``, the
        same on the donated last ``tree``; ``grow(tree, start, sims_key, model,
        belief) -> tree`` runs ``chunk`` simulations from ``start`` on the
        donated ``tree``."""
        sk = _structure_key(key, model, belief)
        if sk not in self._kernels:
            self._kernels[sk] = self._compile(key, model, belief)
        return self._kernels[sk]

    def _compile(self, key, model, belief):
        cfg, chunk = self.cfg, self.chunk

        def root(k, model, belief):
            k_init, k_sims = jax.random.split(search_key(k))
            s = belief.sample(k_init)
            extra = () if self.extra is None else self.extra(cfg, model, belief, s)
            return s, extra, k_sims

        def start(k, model, belief):
            s, extra, k_sims = root(k, model, belief)
            return init_tree(cfg, model, s, extra), k_sims

        def restart(tree, k, model, belief):
            s, extra, k_sims = root(k, model, belief)
            return reset_tree(cfg, model, tree, s, extra), k_sims

        def grow(tree, first, k_sims, model, belief):
            return run_simulations(cfg, model, tree, k_sims, belief.sample, first, chunk,
                                   self.select, self.leaf, self.hook)

        start_c = jax.jit(start).lower(key, model, belief).compile()
        tree, k_sims = jax.eval_shape(start, key, model, belief)
        # the tree is donated: each chunk updates it in place instead of copying
        # all ``capacity`` rows (with 200,001 nodes, 88 MB on RockSample(7,8), the
        # copies halved the simulations that fit 1 s)
        grow_c = jax.jit(grow, donate_argnums=0).lower(
            tree, jax.ShapeDtypeStruct((), jnp.int32), k_sims, model, belief).compile()
        restart_c = jax.jit(restart, donate_argnums=0).lower(tree, key, model, belief).compile()
        return start_c, restart_c, grow_c

    def run(self, key: jax.Array, model: Any, belief: Any,
            time_limit_s: float) -> tuple[SearchTree, float]:
        """Grow one tree until ``time_limit_s`` seconds pass or ``cfg.num_sims``
        simulations ran (a multiple of ``chunk``). Returns ``(tree,
        elapsed_s)``."""
        if not (float(time_limit_s) > 0):
            raise ValueError(f"time_limit_s must be positive, got {time_limit_s}")
        sk = _structure_key(key, model, belief)
        start_c, restart_c, grow_c = self.kernels(key, model, belief)
        chunk, total = self.chunk, int(self.cfg.num_sims)
        t0 = time.perf_counter()
        last = self._last.pop(sk, None)
        if last is None or last.stats.is_deleted():
            tree, k_sims = start_c(key, model, belief)
        else:
            tree, k_sims = restart_c(last, key, model, belief)
        done = 0
        while done + chunk <= total:
            tree = grow_c(tree, np.int32(done), k_sims, model, belief)
            jax.block_until_ready(tree.num_sims)
            done += chunk
            if time.perf_counter() - t0 >= time_limit_s:
                break
        self._last[sk] = tree
        return tree, time.perf_counter() - t0


@dataclasses.dataclass(frozen=True, eq=False)
class TimedPlanner:
    """A tree planner whose ``plan`` runs host side for ``time_limit_s`` seconds.

    ``init(key, model, belief) -> state`` and ``update(key, model, belief, state,
    action, observation) -> (belief, state)`` are a count-budget planner's (pure;
    ``update`` runs jit-compiled, once per structure); ``plan(key, model, belief,
    state) -> (action, state, info)`` grows one tree by the clock
    (:class:`TimedSearch`) and returns the info of
    :func:`~pomdpjax.solvers.tree.root_info` plus ``elapsed_s`` (float, wall
    seconds of the call). Not jit-able or vmappable: one episode per call; a
    batch of episodes is one planner call per episode.

    Attributes:
      search: the :class:`TimedSearch`.
      time_limit_s: the budget of one ``plan`` call (> 0).
      init: the planner's ``init``.
      next_state: ``(tree, state) -> state``, the planner state after a search.
      update_fn: the planner's ``update``.
      name: the planner's name.
    """

    search: TimedSearch
    time_limit_s: float
    init: Callable[..., Any]
    next_state: Callable[[SearchTree, Any], Any]
    update_fn: Callable[..., tuple[Any, Any]]
    name: str = "timed"
    _jit: dict = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        check_time_budget(self.time_limit_s)

    def _fn(self, name: str, fn: Callable) -> Callable:
        if name not in self._jit:
            self._jit[name] = jax.jit(fn)
        return self._jit[name]

    def plan(self, key: jax.Array, model: Any, belief: Any, state: Any,
             time_limit_s: float | None = None) -> tuple:
        """One step's search (``time_limit_s``: this call's budget instead of
        the planner's)."""
        limit = self.time_limit_s if time_limit_s is None else time_limit_s
        tree, elapsed = self.search.run(key, model, belief, limit)
        finish = self._fn("finish", lambda t, s: (best_action(t), self.next_state(t, s)))
        action, new_state = finish(tree, state)
        info = root_info(tree)
        info["elapsed_s"] = elapsed
        return action, new_state, info

    def update(self, key, model, belief, state, action, observation) -> tuple[Any, Any]:
        return self._fn("update", self.update_fn)(key, model, belief, state, action, observation)


_PLANNERS: dict = {}
_MAX_CACHED = 16


def cached_planner(factory: Callable[..., TimedPlanner], chunk_sims: int, max_sims: int,
                   settings: dict) -> TimedPlanner:
    """``factory(time_limit_s, chunk_sims, max_sims, **settings)``, one per
    (factory, chunk_sims, max_sims, settings), kept for later calls (at most
    16, the oldest dropped first), so that the one-call functions
    (``pouct_plan_for_time``) compile once. Settings that cannot be hashed (an
    array prior) build a new planner, which compiles again."""
    build = lambda: factory(1.0, chunk_sims, max_sims, **settings)
    try:
        key = (factory, chunk_sims, max_sims, tuple(sorted(settings.items())))
        hash(key)
    except TypeError:
        return build()
    if key not in _PLANNERS:
        if len(_PLANNERS) >= _MAX_CACHED:
            _PLANNERS.pop(next(iter(_PLANNERS)))
        _PLANNERS[key] = build()
    return _PLANNERS[key]
