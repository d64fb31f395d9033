"""pomdpjax: JAX-vectorised, functional POMDPs.

Models are pure functions over pytrees, beliefs are pytrees with pure ``sample`` /
``update``, planners are bundles of pure functions (``init``, ``plan``, ``update``),
and an episode is one ``lax.scan``: ``jit`` it, ``vmap`` it over seeds.

Importing pomdpjax changes nothing in the process: it sets no XLA flag, starts no
thread and pins no core. The solvers (:mod:`pomdpjax.solvers`) and the main job
(:mod:`pomdpjax.batch`) load on first use. A program that wants the process
settings the command line uses calls them before JAX's first computation::

    import pomdpjax
    pomdpjax.runtime.xla_cpu_defaults()      # XLA:CPU compiler settings (faster tree search)
    pomdpjax.runtime.tune_allocator()        # glibc: keep freed buffers for reuse
    pomdpjax.enable_compilation_cache()      # persistent compilation cache (any time)

(see :mod:`pomdpjax.runtime`).
"""
import importlib as _importlib

from pomdpjax import beliefs, envs, models, policies, runtime, simulate
from pomdpjax.beliefs import Belief, Gaussian, Histogram, Particles, WeightedParticles
from pomdpjax.envs import list_envs, make, make_belief
from pomdpjax.models import (POMDP, Agent, BlackboxPOMDP, ComposedPOMDP, Environment,
                             LinearGaussianPOMDP, Problem, Step, TabularPOMDP, tabular_pomdp)
from pomdpjax.policies import (Planner, belief_policy, fixed_sequence_policy, random_policy)
from pomdpjax.runtime import enable_compilation_cache
from pomdpjax.simulate import EvalResult, Episode, evaluate, run_episode

__version__ = "0.1.0"

#: Loaded on first use (module ``__getattr__``): name -> (module, attribute or None).
_LAZY = {
    "solvers": ("pomdpjax.solvers", None),
    "batch": ("pomdpjax.batch", None),
    "rl": ("pomdpjax.rl", None),
    "list_solvers": ("pomdpjax.solvers", "list_solvers"),
    "make_solver": ("pomdpjax.solvers", "make_solver"),
    "register_solver": ("pomdpjax.solvers", "register_solver"),
}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'pomdpjax' has no attribute {name!r}")
    module, attr = _LAZY[name]
    mod = _importlib.import_module(module)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "beliefs", "envs", "models", "policies", "runtime", "simulate", "solvers", "batch", "rl",
    "Belief", "Gaussian", "Histogram", "Particles", "WeightedParticles",
    "list_envs", "make", "make_belief",
    "POMDP", "Agent", "BlackboxPOMDP", "ComposedPOMDP", "Environment", "LinearGaussianPOMDP",
    "Problem", "Step", "TabularPOMDP", "tabular_pomdp",
    "Planner", "belief_policy", "fixed_sequence_policy", "random_policy",
    "EvalResult", "Episode", "evaluate", "run_episode",
    "list_solvers", "make_solver", "register_solver",
    "enable_compilation_cache",
]
