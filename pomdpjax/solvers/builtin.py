"""The built-in solvers' registry entries: their settings, defaults and needs.

Each solver's settings are declared once here; ``make_solver``, the command line's
flags and ``eval --list`` read them. Factories import their solver module when they
are called, so importing the registry loads no solver.

The tree solvers' registry defaults are chosen for a first run to be a good one
(measured with ``benchmarks/defaults.py``; BENCHMARKS.md, *Planner defaults*): the
subtree is kept between steps (``reuse_tree``), and UCB1's constant is on the
rewards' scale (``R_max - R_min`` of the planning model) unless given. The
functions ``pouct(...)`` / ``pomcp(...)`` keep :class:`TreeSearchConfig`'s own
defaults (a fresh tree, ``c = sqrt(2)``): they are the building blocks.

Setting names are one per concept across solvers: ``num_sims`` (simulations per
step), ``max_depth`` (search depth), ``time_limit`` (an offline solve's seconds),
``horizon`` (a finite horizon), ``max_beliefs`` (PBVI's belief-set cap).
"""
from __future__ import annotations

from pomdpjax.solvers.registry import register_solver
from pomdpjax.solvers.settings import Setting

__all__ = ["TREE_SETTINGS", "ROLLOUT_SETTINGS", "OFFLINE_DEFAULT_TIME_LIMITS",
           "exploration_const"]

_SIMS = Setting("num_sims", int, 1000, "simulations per step", minimum=1)
_DEPTH = Setting("max_depth", int, 20, "search depth (steps below the root)", minimum=1)
_DISCOUNT = Setting("discount", float, None, "discount of the search", minimum=0.0,
                    maximum=1.0, exclusive_minimum=True, auto_doc="the model's")
_ROLLOUT_POLICY = Setting("rollout_policy", callable, None,
                          "rollout policy (key, state) -> action", cli=False,
                          auto_doc="uniform over the legal actions")

TREE_SETTINGS = (
    _SIMS, _DEPTH,
    Setting("exploration_const", float, None, "UCB1 exploration constant c", minimum=0.0,
            auto_doc="R_max - R_min of the planning model"),
    Setting("num_visits_init", int, 0, "visit count of a new (node, action)", minimum=0),
    Setting("value_init", float, 0.0, "value of a new (node, action)"),
    Setting("reuse_tree", bool, True,
            "keep the subtree under the real action and observation for the next step"),
    Setting("max_obs", int, None, "observations kept per (node, action)", minimum=1,
            auto_doc="the model's count when at most 64, else 16"),
    Setting("max_nodes", int, None, "tree capacity in nodes", minimum=2,
            auto_doc="num_sims + 1, or 2 num_sims + 1 with reuse_tree"),
    _DISCOUNT, _ROLLOUT_POLICY,
    Setting("action_prior", callable, None,
            "state -> (visits[A], values[A]) prior of new nodes", cli=False,
            auto_doc="num_visits_init, value_init"),
)
ROLLOUT_SETTINGS = (_SIMS, _DEPTH, _DISCOUNT, _ROLLOUT_POLICY)

#: Default ``time_limit`` (seconds) of the offline solvers; ``None``: to convergence.
OFFLINE_DEFAULT_TIME_LIMITS = {"qmdp": None, "fib": None, "vi": 60.0, "pbvi": 10.0}


def _time_limit(solver: str) -> Setting:
    d = OFFLINE_DEFAULT_TIME_LIMITS[solver]
    return Setting("time_limit", float, d, "seconds for the offline solve", minimum=0.0,
                   exclusive_minimum=True, auto_doc="until converged")


def exploration_const(model, cfg) -> float:
    """The config's constant, or by default ``R_max - R_min`` of the planning model
    (:func:`pomdpjax.solvers.scale.auto_exploration_const`; exact for tabular and
    small enumerable models, else estimated from random walks seeded with
    ``jax.random.key(0)``, so the same model always gets the same constant)."""
    if cfg.exploration_const is not None:
        return float(cfg.exploration_const)
    import jax

    from pomdpjax.solvers.scale import auto_exploration_const

    return float(auto_exploration_const(model, jax.random.key(0)))


def _tree_config(model, cfg):
    from pomdpjax.solvers.tree import TreeSearchConfig

    return TreeSearchConfig(
        num_sims=cfg.num_sims, max_depth=cfg.max_depth, discount=cfg.discount,
        exploration_const=exploration_const(model, cfg), num_visits_init=cfg.num_visits_init,
        value_init=cfg.value_init, rollout_policy=cfg.rollout_policy,
        action_prior=cfg.action_prior, max_obs=cfg.max_obs, max_nodes=cfg.max_nodes,
        reuse_tree=cfg.reuse_tree)


def _pouct(model, cfg):
    from pomdpjax.models.specs import require_discrete
    from pomdpjax.solvers.pouct import pouct_from_config

    require_discrete(model, "PO-UCT")

    return pouct_from_config(_tree_config(model, cfg))


def _pomcp(model, cfg):
    from pomdpjax.models.specs import require_discrete
    from pomdpjax.solvers.pomcp import pomcp_from_config

    require_discrete(model, "POMCP")

    return pomcp_from_config(_tree_config(model, cfg))


def _timed_config(model, cfg):
    """A timed search's config: a fresh tree per step, ``num_sims`` its cap."""
    import dataclasses

    return dataclasses.replace(_tree_config(model, cfg), reuse_tree=False)


def _pouct_timed(model, cfg, seconds):
    from pomdpjax.solvers.pouct import pouct_timed_from_config

    return pouct_timed_from_config(_timed_config(model, cfg), seconds)


def _pomcp_timed(model, cfg, seconds):
    from pomdpjax.solvers.pomcp import pomcp_timed_from_config

    return pomcp_timed_from_config(_timed_config(model, cfg), seconds)


def _porollout(model, cfg):
    from pomdpjax.solvers.porollout import porollout

    return porollout(num_sims=cfg.num_sims, max_depth=cfg.max_depth, discount=cfg.discount,
                     rollout_policy=cfg.rollout_policy)


def _solve_qmdp(model, cfg):
    from pomdpjax.solvers.qmdp import qmdp

    return qmdp(model, tol=cfg.tol, time_limit=cfg.time_limit)


def _solve_fib(model, cfg):
    from pomdpjax.solvers.qmdp import fast_informed_bound

    return fast_informed_bound(model, tol=cfg.tol, time_limit=cfg.time_limit)


def _solve_vi(model, cfg):
    from pomdpjax.solvers.vi import pruned_value_iteration

    return pruned_value_iteration(model, horizon=cfg.horizon, tol=cfg.tol,
                                  time_limit=cfg.time_limit)


def _solve_pbvi(model, cfg):
    from pomdpjax.solvers.pbvi import pbvi

    return pbvi(model, cfg.time_limit, max_beliefs=cfg.max_beliefs, seed=cfg.seed,
                upper_bound=cfg.upper_bound, policy_vectors=cfg.policy_vectors,
                target_lower=cfg.target_lower)


def _offline_factory(name, solve):
    def factory(model, cfg):
        return solve(model, cfg).policy.as_planner(name)

    return factory


def _tol(default: float) -> Setting:
    return Setting("tol", float, default, "stop when the value changes by at most this",
                   minimum=0.0, exclusive_minimum=True)


def _mos_greedy(model, cfg):
    from pomdpjax.envs.mos import agent
    from pomdpjax.envs.mos.baselines import greedy_policy

    return greedy_policy(agent(model), find_threshold=cfg.find_threshold)


def _mos_random(model, cfg):
    from pomdpjax.envs.mos.baselines import random_legal_policy

    return random_legal_policy()


def _search3d_greedy(model, cfg):
    from pomdpjax.envs.search3d import agent
    from pomdpjax.envs.search3d.baselines import greedy_policy

    return greedy_policy(agent(model), find_threshold=cfg.find_threshold)


def _search3d_pouct(model, cfg):
    from pomdpjax.envs.search3d.heuristic import coverage_pouct

    return coverage_pouct(cfg.num_sims, cfg.max_depth, cfg.exploration_const)


def _search3d_random(model, cfg):
    from pomdpjax.envs.search3d.baselines import random_legal_policy

    return random_legal_policy()


def _ppo(model, cfg):
    from pomdpjax.solvers.ppo import check_params, load_params, ppo_planner

    if cfg.params_file is None:
        raise ValueError("ppo needs params_file: the .npz that pomdpjax.solvers.ppo.save_params "
                         "wrote (benchmarks/rl.py --save PATH trains and writes one)")
    params, _ = load_params(cfg.params_file)
    check_params(params, model)
    return ppo_planner(params, greedy=cfg.greedy)


def _register() -> None:
    register_solver("pouct", _pouct, TREE_SETTINGS, rollout=True, tree=True, timed=_pouct_timed,
                    description="PO-UCT: UCT over histories from any belief")
    register_solver("pomcp", _pomcp, TREE_SETTINGS, rollout=True, tree=True,
                    particle_belief=True, timed=_pomcp_timed,
                    description="POMCP: PO-UCT whose nodes keep particle beliefs")
    register_solver("porollout", _porollout, ROLLOUT_SETTINGS, rollout=True,
                    description="PO-rollout: each root action scored by Monte-Carlo rollouts")
    register_solver("mos-greedy", _mos_greedy, (
        Setting("find_threshold", float, 0.99, "the goal's probability needed to Find after a "
                "Look", minimum=0.0, maximum=1.0),),
                    description="multi-object search only: go to the most likely unfound "
                                "target's cell, Look, Find (greedy coverage)")
    register_solver("mos-random", _mos_random, (),
                    description="multi-object search only: uniform over the legal actions "
                                "of the last observed robot pose")
    register_solver("search3d-greedy", _search3d_greedy, (
        Setting("find_threshold", float, 0.99, "the in-view probability of an unfound target "
                "needed to Detect", minimum=0.0, maximum=1.0),),
                    description="3D object search only: go look at the most likely unfound "
                                "target's voxel, Detect when one is in view (greedy coverage)")
    register_solver("search3d-pouct", _search3d_pouct, (
        Setting("num_sims", int, 400, "simulations per step", minimum=1),
        Setting("max_depth", int, 10, "search depth (steps below the root)", minimum=1),
        Setting("exploration_const", float, 1000.0, "UCB1 exploration constant c", minimum=0.0)),
                    description="3D object search only: PO-UCT with the coverage leaf and the "
                                "greedy and Detect priors (search3d.heuristic.coverage_pouct)")
    register_solver("search3d-random", _search3d_random, (),
                    description="3D object search only: uniform over the legal actions of "
                                "the last observed robot")
    register_solver("ppo", _ppo, (
        Setting("params_file", str, None, "trained PPO params (.npz from ppo.save_params)",
                auto_doc="required"),
        Setting("greedy", bool, True, "act on the most likely action (else sample the policy)")),
                    description="recurrent PPO policy (pomdpjax.solvers.ppo) from a params file; "
                                "ignores the belief")
    offline = {
        "qmdp": (_solve_qmdp, (_time_limit("qmdp"), _tol(1e-4)),
                 "QMDP: greedy on the MDP's Q-values (an upper bound)"),
        "fib": (_solve_fib, (_time_limit("fib"), _tol(1e-4)),
                "the fast informed bound's greedy policy (an upper bound)"),
        "vi": (_solve_vi, (_time_limit("vi"), _tol(1e-3),
                           Setting("horizon", int, None, "finite horizon", minimum=1,
                                   auto_doc="infinite (to convergence)")),
               "exact value iteration with incremental pruning"),
        "pbvi": (_solve_pbvi, (
            _time_limit("pbvi"),
            Setting("max_beliefs", int, None, "cap on the belief set", minimum=1,
                    auto_doc="from the model's size"),
            Setting("seed", int, 0, "seed of the belief-set expansion"),
            Setting("upper_bound", str, "auto", "upper bound kept beside the lower bound",
                    choices=("auto", "sawtooth", "fib")),
            Setting("policy_vectors", str, "all", "vectors kept in the policy",
                    choices=("all", "final")),
            Setting("target_lower", float, None, "stop once the lower bound at b0 reaches this",
                    auto_doc="none (run to the time limit or the bounds' gap)")),
                 "point-based value iteration with a sawtooth / FIB upper bound"),
    }
    for name, (solve, settings, text) in offline.items():
        register_solver(name, _offline_factory(name, solve), settings, kind="offline",
                        enumerable=True, solve=solve, description=text)


_register()
