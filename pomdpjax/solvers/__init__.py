"""Solvers: online tree search and offline value iteration, behind one registry.

``make_solver(name, model, settings)`` builds any registered solver from its typed
settings (:mod:`pomdpjax.solvers.settings`); ``describe_solvers()`` prints every
solver's settings with their defaults. Solver modules load when first used.
"""
from pomdpjax.solvers.registry import (SolverSpec, describe_solvers, list_solvers, make_solver,
                                       register_solver, solver_config, solver_spec)
from pomdpjax.solvers.settings import Setting, SettingsError
from pomdpjax.solvers import builtin as _builtin  # registers the built-in solvers

__all__ = ["list_solvers", "make_solver", "register_solver", "solver_spec", "solver_config",
           "describe_solvers", "SolverSpec", "Setting", "SettingsError"]
