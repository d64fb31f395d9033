"""PO-UCT (Silver & Veness 2010, without the particle belief): UCT over histories
from any belief, one root state drawn from the belief per simulation.

The planner searches a fresh tree at every step (the fixed-capacity tree of
:mod:`pomdpjax.solvers.tree`), or with ``reuse_tree=True`` keeps the subtree under
the real action and observation (:func:`~pomdpjax.solvers.tree.reroot`) and adds
``num_sims`` simulations to it; the belief is updated by the belief's own
``update``. Everything is jit-able and vmappable: ``jax.vmap(planner.plan, in_axes=(0,
None, 0, None))`` plans for a batch of beliefs with one call.

Example::

    planner = pouct(num_sims=1000, max_depth=10, exploration_const=50.0)
    action, _, info = planner.plan(key, model, Histogram.from_model(model), ())
"""
from __future__ import annotations

import math
from typing import Any, Callable

import jax

from pomdpjax.policies import Planner, belief_update
from pomdpjax.solvers.timed import TimedPlanner, TimedSearch, cached_planner
from pomdpjax.solvers.tree import (KeptTree, LeafEvaluation, SelectionRule, TreeSearchConfig,
                                   best_action, check_tree_model, init_tree, root_info,
                                   run_simulations, search_key)

__all__ = ["pouct", "pouct_from_config", "pouct_plan_for_time", "pouct_for_time",
           "pouct_timed_from_config", "KeptTree"]


def _check_belief(belief: Any, name: str) -> None:
    if not callable(getattr(belief, "sample", None)):
        raise TypeError(f"{name} needs a belief with sample(key) -> state, got "
                        f"{type(belief).__name__}")


def pouct_from_config(cfg: TreeSearchConfig, name: str = "pouct", *,
                      select: SelectionRule | None = None,
                      leaf: LeafEvaluation | None = None,
                      search: Callable[..., tuple] | None = None,
                      prepare: Callable[[Any], Any] | None = None) -> Planner:
    """A PO-UCT :class:`Planner` from a :class:`TreeSearchConfig`.

    ``plan(key, model, belief, state) -> (action, state, info)`` with the info of
    :func:`pomdpjax.solvers.tree.root_info`; the planner state is ``()`` (the
    kept tree with ``reuse_tree``). ``select`` and ``leaf`` replace UCB1 and
    the rollout (the seams of :func:`pomdpjax.solvers.tree.simulate`).
    ``search(model, belief) -> (search_model, sample, leaf, cfg)``, called by
    ``init`` and ``plan``, sets up each search from the belief (it checks its
    arguments itself): the tree is searched on ``search_model`` from root
    states ``sample(key)``, with that leaf evaluation and config (e.g. an
    action prior built from the belief). ``prepare(model) -> aux`` (a pytree)
    is computed once, by ``init``, and kept in the planner state (``(aux,
    tree state)``); ``search`` is then called as ``search(model, belief, aux)``:
    the place for what depends on the model alone (tables), so that ``plan``
    does not rebuild it every step.
    """
    def setup(model, belief, aux):
        if search is not None:
            return search(model, belief) if prepare is None else search(model, belief, aux)
        check_tree_model(model, "PO-UCT")
        _check_belief(belief, "PO-UCT")
        return model, belief.sample, leaf, cfg

    def split(state):
        return (None, state) if prepare is None else state

    def join(aux, tree_state):
        return tree_state if prepare is None else (aux, tree_state)

    def init(key, model, belief):
        aux = None if prepare is None else prepare(model)
        search_model, sample, _, run_cfg = setup(model, belief, aux)
        if not cfg.reuse_tree:
            return join(aux, ())
        return join(aux, KeptTree.of(init_tree(run_cfg, search_model, sample(key)), False))

    def plan(key, model, belief, state):
        aux, kept = split(state)
        search_model, sample, run_leaf, run_cfg = setup(model, belief, aux)
        k_init, k_sims = jax.random.split(search_key(key))
        tree = init_tree(run_cfg, search_model, sample(k_init))
        if cfg.reuse_tree:
            tree = kept.resume(tree)
        tree = run_simulations(run_cfg, search_model, tree, k_sims, sample, 0, cfg.num_sims,
                               select, run_leaf)
        new = KeptTree.of(tree) if cfg.reuse_tree else kept
        return best_action(tree), join(aux, new), root_info(tree)

    def update(key, model, belief, state, action, observation):
        aux, kept = split(state)
        belief, kept = belief_update(key, model, belief, kept, action, observation)
        if cfg.reuse_tree:
            kept = KeptTree.subtree(cfg, kept.tree, action, model.obs_key(observation))
        return belief, join(aux, kept)

    return Planner(init, plan, update, name)


def pouct(num_sims: int = 1000, max_depth: int = 20, discount: float | None = None,
          exploration_const: float = math.sqrt(2.0), num_visits_init: int = 0,
          value_init: float = 0.0, rollout_policy=None, action_prior=None,
          max_obs: int | None = None, max_nodes: int | None = None,
          reuse_tree: bool = False) -> Planner:
    """PO-UCT planner (see :class:`pomdpjax.solvers.tree.TreeSearchConfig` for the
    settings; ``discount=None`` uses the model's)."""
    cfg = TreeSearchConfig(num_sims=num_sims, max_depth=max_depth, discount=discount,
                           exploration_const=exploration_const, num_visits_init=num_visits_init,
                           value_init=value_init, rollout_policy=rollout_policy,
                           action_prior=action_prior, max_obs=max_obs, max_nodes=max_nodes,
                           reuse_tree=reuse_tree)
    return pouct_from_config(cfg)


def pouct_timed_from_config(cfg: TreeSearchConfig, time_limit_s: float, chunk_sims: int = 256,
                            name: str = "pouct", *, select: SelectionRule | None = None,
                            leaf: LeafEvaluation | None = None) -> TimedPlanner:
    """A PO-UCT :class:`~pomdpjax.solvers.timed.TimedPlanner` from a config whose
    ``num_sims`` caps one call's simulations (``reuse_tree`` is not offered: each
    call searches a fresh tree)."""
    if cfg.reuse_tree:
        raise ValueError("planning by time searches a fresh tree per step: reuse_tree=False")
    base = pouct_from_config(cfg, name)

    def init(key, model, belief):
        check_tree_model(model, "PO-UCT")
        _check_belief(belief, "PO-UCT")
        return base.init(key, model, belief)

    return TimedPlanner(TimedSearch(cfg, chunk_sims, select=select, leaf=leaf), time_limit_s,
                        init, lambda tree, state: state, base.update, name)


def pouct_for_time(time_limit_s: float, chunk_sims: int = 256, max_sims: int = 1_000_000,
                   **settings) -> TimedPlanner:
    """PO-UCT planning ``time_limit_s`` seconds per ``plan`` call, host side, its
    kernels compiled once per (model, belief) structure
    (:class:`~pomdpjax.solvers.timed.TimedPlanner`): chunks of ``chunk_sims``
    simulations until the time passes or ``max_sims`` ran. ``settings``: those
    of :func:`pouct` but ``num_sims`` and ``reuse_tree``."""
    cfg = TreeSearchConfig(num_sims=max_sims, **settings)
    return pouct_timed_from_config(cfg, time_limit_s, chunk_sims)


def pouct_plan_for_time(key: jax.Array, model: Any, belief: Any, time_limit_s: float,
                        chunk_sims: int = 256, max_sims: int = 1_000_000, **settings) -> tuple:
    """Plan one step by wall-clock budget (host side): chunks of ``chunk_sims``
    simulations until ``time_limit_s`` passes or ``max_sims`` ran. Calls with the
    same ``chunk_sims``, ``max_sims`` and settings reuse one compiled search
    (:func:`pouct_for_time`).

    Returns ``(action, info)``; ``info["num_sims"]`` is the number that ran and
    ``info["elapsed_s"]`` the wall time.
    """
    check_tree_model(model, "PO-UCT")
    _check_belief(belief, "PO-UCT")
    planner = cached_planner(pouct_for_time, chunk_sims, max_sims, settings)
    action, _, info = planner.plan(key, model, belief, (), time_limit_s)
    return action, info
