"""The solver registry used by ``pomdpjax eval --solver NAME``.

A solver factory has the signature ``factory(model, settings) -> Planner`` where
``settings`` is a dict of the command line's solver options (``sims``,
``max_depth``, ``exploration_const``, ``time_limit``, ...; absent options are
``None``); each factory reads the ones it understands.
"""
from __future__ import annotations

from typing import Any, Callable

__all__ = ["register_solver", "make_solver", "list_solvers"]

_SOLVERS: dict[str, Callable[[Any, dict], Any]] = {}


def register_solver(name: str, factory: Callable[[Any, dict], Any]) -> None:
    _SOLVERS[name.lower()] = factory


def make_solver(name: str, model: Any, settings: dict | None = None) -> Any:
    """Build the planner ``name`` for ``model``; unknown names list the valid ones."""
    key = str(name).lower()
    if key not in _SOLVERS:
        raise ValueError(f"unknown solver {name!r}; valid names: {', '.join(list_solvers())}")
    return _SOLVERS[key](model, dict(settings or {}))


def list_solvers() -> list[str]:
    return sorted(_SOLVERS)


def _random(model, settings):
    from pomdpjax.policies import random_policy

    return random_policy()


register_solver("random", _random)
