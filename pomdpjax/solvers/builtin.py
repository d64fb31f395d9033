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
                target_lower=cfg.target_lower, backend=cfg.backend)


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


# --- POMCPOW and PFT-DPW (progressive widening; pomdpjax.solvers.pomcpow / .pft) -----
#: The settings the POMCPOW paper (Sunberg & Kochenderfer, ICAPS 2018) tuned per
#: problem, by registry name; the registry's defaults are POMCPOW.jl's generic ones
#: (docs/continuous_solvers.md tabulates both; benchmarks/continuous.py uses these).
WIDENING_PAPER_SETTINGS = {
    "pomcpow": {
        "lasertag": {"exploration_const": 26.0, "k_observation": 4.0, "alpha_observation": 1 / 35},
        "simple-lightdark": {"exploration_const": 90.0, "k_observation": 5.0,
                             "alpha_observation": 1 / 15},
        "subhunt": {"exploration_const": 17.0, "k_observation": 6.0, "alpha_observation": 1 / 100},
        "vdptag": {"exploration_const": 110.0, "k_action": 30.0, "alpha_action": 1 / 30,
                   "k_observation": 5.0, "alpha_observation": 1 / 100},
    },
    "pft": {
        "lasertag": {"exploration_const": 26.0, "k_observation": 4.0, "alpha_observation": 1 / 35,
                     "num_particles": 20},
        "simple-lightdark": {"exploration_const": 100.0, "k_observation": 4.0,
                             "alpha_observation": 1 / 10, "num_particles": 20},
        "subhunt": {"exploration_const": 100.0, "k_observation": 2.0, "alpha_observation": 1 / 10,
                    "num_particles": 20},
        "vdptag": {"exploration_const": 70.0, "k_action": 20.0, "alpha_action": 1 / 25,
                   "k_observation": 8.0, "alpha_observation": 1 / 85, "num_particles": 20},
    },
}


def _widening_settings(particles: int, particles_help: str) -> tuple:
    def k(name, what):
        return Setting(name, float, 10.0, f"{what} widening: k in 'a new child while children "
                       f"<= k N^alpha'", minimum=0.0, exclusive_minimum=True)

    def alpha(name, what):
        return Setting(name, float, 0.5, f"{what} widening: alpha (in (0, 1))", minimum=0.0,
                       maximum=1.0, exclusive_minimum=True)

    return (
        _SIMS, _DEPTH,
        Setting("exploration_const", float, None, "UCB1 exploration constant c", minimum=0.0,
                auto_doc="R_max - R_min of the planning model"),
        k("k_action", "action"), alpha("alpha_action", "action"),
        k("k_observation", "observation"), alpha("alpha_observation", "observation"),
        Setting("action_widening", bool, None, "add actions by progressive widening",
                auto_doc="on for Box actions, off for Discrete"),
        Setting("num_particles", int, particles, particles_help, minimum=1),
        Setting("max_actions", int, None, "action slots per node", minimum=1,
                auto_doc="the action count, or ceil(k_action num_sims^alpha_action) <= 64"),
        Setting("max_obs", int, None, "observation children per (node, action)", minimum=1,
                auto_doc="ceil(k_observation num_sims^alpha_observation) <= 64"),
        Setting("max_nodes", int, None, "tree capacity in nodes", minimum=2,
                auto_doc="num_sims + 1"),
        _DISCOUNT, _ROLLOUT_POLICY,
        Setting("leaf_value", callable, None, "(state, steps_left) -> value of a new leaf",
                cli=False, auto_doc="a rollout"),
        Setting("leaf", str, "paper", "paper: when neither leaf_value nor rollout_policy is "
                "given, the model's paper_leaf(solver) where it has one (the POMCPOW paper's "
                "leaf estimator); rollout: random rollouts", choices=("paper", "rollout")),
        Setting("root_action", str, "paper", "paper: the model's paper_root_action(solver) "
                "where it has one (VDP Tag: the first root action moves at the target's next "
                "most likely position); none: the root's actions are widened as any node's",
                choices=("paper", "none")))


POMCPOW_SETTINGS = _widening_settings(32, "weighted particles kept per observation node")
PFT_SETTINGS = _widening_settings(20, "particles m of every belief node")


def _paper_leaf(model, cfg, solver: str) -> dict:
    """``leaf_value`` / ``rollout_policy``: the config's, or with ``leaf='paper'`` and
    neither given, the model's ``paper_leaf(solver)`` (Laser Tag, Sub Hunt, VDP Tag)."""
    given = {"leaf_value": cfg.leaf_value, "rollout_policy": cfg.rollout_policy}
    hook = getattr(model, "paper_leaf", None)
    if cfg.leaf != "paper" or cfg.leaf_value is not None or cfg.rollout_policy is not None \
            or hook is None:
        return given
    return {**given, **hook(solver)}


def _widening_config(model, cfg, solver: str):
    from pomdpjax.solvers.widening import WideningConfig

    try:
        c = exploration_const(model, cfg)
    except (AttributeError, TypeError, NotImplementedError) as e:     # e.g. Box actions
        raise ValueError(f"exploration_const: R_max - R_min cannot be estimated for "
                         f"{type(model).__name__} ({e}); give exploration_const") from None
    return WideningConfig(
        num_sims=cfg.num_sims, max_depth=cfg.max_depth, discount=cfg.discount,
        exploration_const=c, k_action=cfg.k_action,
        alpha_action=cfg.alpha_action, k_observation=cfg.k_observation,
        alpha_observation=cfg.alpha_observation, action_widening=cfg.action_widening,
        num_particles=cfg.num_particles, max_actions=cfg.max_actions, max_obs=cfg.max_obs,
        max_nodes=cfg.max_nodes, root_action=_paper_root_action(model, cfg, solver),
        **_paper_leaf(model, cfg, solver))


def _paper_root_action(model, cfg, solver: str):
    """With ``root_action='paper'``, the model's ``paper_root_action(solver)``
    where it has one (VDP Tag), else ``None``."""
    hook = getattr(model, "paper_root_action", None)
    return hook(solver) if cfg.root_action == "paper" and hook is not None else None


def _pomcpow(model, cfg):
    from pomdpjax.solvers.pomcpow import pomcpow_from_config

    return pomcpow_from_config(_widening_config(model, cfg, "pomcpow"))


def _pft(model, cfg):
    from pomdpjax.solvers.pft import pft_from_config

    return pft_from_config(_widening_config(model, cfg, "pft"))


def _widening_timed_config(model, cfg, solver: str):
    import dataclasses

    from pomdpjax.solvers.widening import TIMED_MAX_SIMS

    c = _widening_config(model, cfg, solver)
    return dataclasses.replace(c, num_sims=min(int(c.num_sims), TIMED_MAX_SIMS))


def _pomcpow_timed(model, cfg, seconds):
    from pomdpjax.solvers.pomcpow import pomcpow_timed_from_config

    return pomcpow_timed_from_config(_widening_timed_config(model, cfg, "pomcpow"), seconds)


def _pft_timed(model, cfg, seconds):
    from pomdpjax.solvers.pft import pft_timed_from_config

    return pft_timed_from_config(_widening_timed_config(model, cfg, "pft"), seconds)


def _despot_config(model, cfg):
    from pomdpjax.solvers.despot import DespotConfig

    return DespotConfig(
        num_sims=cfg.num_sims, max_depth=cfg.max_depth, num_scenarios=cfg.num_scenarios,
        regularization=cfg.regularization, xi=cfg.xi, discount=cfg.discount,
        upper_bound=cfg.upper_heuristic, upper_value=cfg.upper_value, r_max=cfg.r_max,
        rollout_policy=cfg.rollout_policy, max_nodes=cfg.max_nodes, max_obs=cfg.max_obs)


def _despot(model, cfg):
    from pomdpjax.models.specs import require_discrete
    from pomdpjax.solvers.despot import despot_from_config

    require_discrete(model, "DESPOT")
    return despot_from_config(_despot_config(model, cfg), model)


def _despot_timed(model, cfg, seconds):
    from pomdpjax.solvers.despot import despot_timed_from_config

    return despot_timed_from_config(_despot_config(model, cfg), model, seconds)


#: DESPOT's settings; K, depth and xi are DESPOT's C++ defaults, lambda ARDESPOT.jl's
DESPOT_SETTINGS = (
    Setting("num_sims", int, 100, "simulations per step", minimum=1),   # DESPOT's trials
    Setting("max_depth", int, 90, "search depth (steps below the root)", minimum=1),
    Setting("num_scenarios", int, 500, "sampled scenarios K", minimum=1),
    Setting("regularization", float, 0.01, "lambda: the cost of each policy-tree node",
            minimum=0.0),
    Setting("xi", float, 0.95, "gap fraction of the weighted excess uncertainty", minimum=0.0,
            maximum=1.0, exclusive_minimum=True),
    Setting("upper_heuristic", str, "auto", "upper-bound heuristic of the trials (auto: fib if "
            "tabular, else rmax)", choices=("auto", "fib", "rmax")),
    Setting("r_max", float, None, "largest one-step reward of the rmax bound",
            auto_doc="the model's reward range"),
    Setting("max_nodes", int, 4096, "tree capacity in nodes", minimum=2),
    Setting("max_obs", int, None, "children per (node, action)", minimum=1,
            auto_doc="min(num_obs, K) when num_obs <= 64, else min(16, K)"),
    _DISCOUNT, _ROLLOUT_POLICY,
    Setting("upper_value", callable, None, "(state, steps_left) -> upper bound on a "
            "scenario's return", cli=False, auto_doc="upper_heuristic"),
)


def _register() -> None:
    register_solver("pouct", _pouct, TREE_SETTINGS, rollout=True, tree=True, timed=_pouct_timed,
                    description="PO-UCT: UCT over histories from any belief")
    register_solver("pomcp", _pomcp, TREE_SETTINGS, rollout=True, tree=True,
                    particle_belief=True, timed=_pomcp_timed,
                    description="POMCP: PO-UCT whose nodes keep particle beliefs")
    register_solver("pomcpow", _pomcpow, POMCPOW_SETTINGS, rollout=True, timed=_pomcpow_timed,
                    description="POMCPOW: progressive widening on actions and observations, "
                                "weighted particles per observation node (continuous spaces)")
    register_solver("pft", _pft, PFT_SETTINGS, rollout=True, timed=_pft_timed,
                    description="PFT-DPW: a tree of m-particle beliefs with double "
                                "progressive widening")
    register_solver("porollout", _porollout, ROLLOUT_SETTINGS, rollout=True,
                    description="PO-rollout: each root action scored by Monte-Carlo rollouts")
    register_solver("despot", _despot, DESPOT_SETTINGS, rollout=True, timed=_despot_timed,
                    description="AR-DESPOT: K sampled scenarios, regularised lower and upper "
                                "bounds, trials by weighted excess uncertainty")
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
                    auto_doc="none (run to the time limit or the bounds' gap)"),
            Setting("backend", str, "auto", "numpy (host, nothing compiled) or xla; auto: numpy "
                    "for small dense models", choices=("auto", "xla", "numpy"))),
                 "point-based value iteration with a sawtooth / FIB upper bound"),
    }
    for name, (solve, settings, text) in offline.items():
        register_solver(name, _offline_factory(name, solve), settings, kind="offline",
                        enumerable=True, solve=solve, description=text)


_register()
