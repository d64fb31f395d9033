"""Solvers: online tree search and offline value iteration, behind one registry."""
from pomdpjax.solvers.registry import list_solvers, make_solver, register_solver
from pomdpjax.solvers import pomcp as _pomcp, porollout as _porollout, pouct as _pouct  # registers pouct/pomcp/porollout
from pomdpjax.solvers import pbvi as _pbvi, qmdp as _qmdp, vi as _vi  # registers vi/qmdp/fib/pbvi

__all__ = ["list_solvers", "make_solver", "register_solver"]
