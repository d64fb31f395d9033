"""pomdpjax: JAX-vectorised, functional POMDPs.

Models are pure functions over pytrees, beliefs are pytrees with pure ``sample`` /
``update``, planners are bundles of pure functions (``init``, ``plan``, ``update``),
and an episode is one ``lax.scan``: ``jit`` it, ``vmap`` it over seeds.
"""
from pomdpjax import beliefs, envs, models, policies, simulate, solvers
from pomdpjax.beliefs import Belief, Gaussian, Histogram, Particles, WeightedParticles
from pomdpjax.envs import list_envs, make, make_belief
from pomdpjax.models import (POMDP, Agent, BlackboxPOMDP, ComposedPOMDP, Environment,
                             LinearGaussianPOMDP, Problem, Step, TabularPOMDP, tabular_pomdp)
from pomdpjax.policies import (Planner, belief_policy, fixed_sequence_policy, random_policy)
from pomdpjax.simulate import EvalResult, Episode, evaluate, run_episode
from pomdpjax.solvers import list_solvers, make_solver, register_solver

__version__ = "0.1.0"

__all__ = [
    "beliefs", "envs", "models", "policies", "simulate", "solvers",
    "Belief", "Gaussian", "Histogram", "Particles", "WeightedParticles",
    "list_envs", "make", "make_belief",
    "POMDP", "Agent", "BlackboxPOMDP", "ComposedPOMDP", "Environment", "LinearGaussianPOMDP",
    "Problem", "Step", "TabularPOMDP", "tabular_pomdp",
    "Planner", "belief_policy", "fixed_sequence_policy", "random_policy",
    "EvalResult", "Episode", "evaluate", "run_episode",
    "list_solvers", "make_solver", "register_solver",
]
