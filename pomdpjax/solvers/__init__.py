"""Solvers: online tree search and offline value iteration, behind one registry."""
from pomdpjax.solvers.registry import list_solvers, make_solver, register_solver

__all__ = ["list_solvers", "make_solver", "register_solver"]
