"""The environment registry: ``pomdpjax.make("rocksample-7-8")``.

A registered entry is a factory ``(**kwargs) -> model`` and, optionally, a default
belief factory ``(key, model) -> belief`` that the command line uses, and a
domain-knowledge hook ``knowledge(model) -> (agent_model, rollout_policy)`` that
``pomdpjax eval --rollout knowledge`` uses (the agent plans on ``agent_model``,
which may carry extra history fields or rule out illegal actions, and its tree
search rolls out with ``rollout_policy``; the environment keeps ``model``), and an
exact-belief factory ``exact_belief(model) -> belief`` that ``pomdpjax eval --belief
exact`` uses (Bayes' rule in closed form, for planners that accept any belief), and an
agent hook ``agent(model) -> agent_model`` for environments whose agent plans on
another model than the one that runs the world (the MJX search: physics runs the
world, the agent plans on voxels); without one the agent plans on ``model``. Names
are case-insensitive. A name may be a pattern with integer fields (``rocksample-N-K``):
the factory receives the fields as positional arguments.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any, Callable

__all__ = ["register", "make", "make_belief", "make_exact_belief", "make_knowledge", "make_agent",
           "list_envs", "list_knowledge_envs", "list_exact_belief_envs", "EnvSpec"]


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    name: str
    factory: Callable[..., Any]
    belief: Callable[[Any, Any], Any] | None
    pattern: re.Pattern | None
    description: str
    knowledge: Callable[[Any], tuple[Any, Any]] | None = None
    exact_belief: Callable[[Any], Any] | None = None
    agent: Callable[[Any], Any] | None = None


_ENVS: dict[str, EnvSpec] = {}


def register(name: str, factory: Callable[..., Any], belief: Callable | None = None,
             description: str = "", knowledge: Callable[[Any], tuple[Any, Any]] | None = None,
             exact_belief: Callable[[Any], Any] | None = None,
             agent: Callable[[Any], Any] | None = None) -> None:
    """Register ``factory`` under ``name``; ``N``/``K`` style fields in ``name``
    written as ``{n}`` become integer arguments (``"rocksample-{n}-{k}"``).
    ``belief``, ``knowledge``, ``exact_belief`` and ``agent`` are the optional hooks
    described above."""
    key = name.lower()
    pattern = None
    if "{" in key:
        rx = re.sub(r"\\\{\w+\\\}", r"(\\d+)", re.escape(key))
        pattern = re.compile(rf"^{rx}$")
    _ENVS[key] = EnvSpec(key, factory, belief, pattern, description, knowledge, exact_belief,
                         agent)


def _lookup(name: str) -> tuple[EnvSpec, tuple[int, ...]]:
    key = str(name).lower()
    if key in _ENVS and _ENVS[key].pattern is None:
        return _ENVS[key], ()
    for spec in _ENVS.values():
        if spec.pattern is not None:
            m = spec.pattern.match(key)
            if m:
                return spec, tuple(int(g) for g in m.groups())
    raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(list_envs())}")


def make(name: str, **kwargs: Any) -> Any:
    """Build the registered model ``name`` (keyword arguments go to its factory).

    Raises:
      ValueError: for an unknown name, listing the valid ones.
    """
    spec, fields = _lookup(name)
    return spec.factory(*fields, **kwargs)


def make_belief(name: str, key: Any, model: Any) -> Any:
    """The registered default initial belief of ``name`` for ``model``."""
    spec, _ = _lookup(name)
    if spec.belief is None:
        from pomdpjax.beliefs import Particles

        return Particles.from_model(key, model, 1000)
    return spec.belief(key, model)


def _hook(name: str, field: str, what: str) -> Callable:
    """The optional hook ``field`` of ``name``; a ``ValueError`` naming the
    environments that have one when it is missing."""
    spec, _ = _lookup(name)
    fn = getattr(spec, field)
    if fn is None:
        raise ValueError(f"environment {name!r} has no {what}; environments with one: "
                         f"{', '.join(_names_with(field))}")
    return fn


def _names_with(field: str) -> list[str]:
    return sorted(k for k, v in _ENVS.items() if getattr(v, field) is not None)


def make_knowledge(name: str, model: Any) -> tuple[Any, Any]:
    """``(agent_model, rollout_policy)`` from the domain-knowledge hook of ``name``.

    Raises:
      ValueError: when ``name`` has no such hook, listing the names that have one.
    """
    return _hook(name, "knowledge", "domain-knowledge rollout")(model)


def make_agent(name: str, model: Any) -> Any:
    """The model the agent of ``name`` plans and filters with, for the environment
    ``model``: its agent hook's, else ``model`` itself."""
    spec, _ = _lookup(name)
    return model if spec.agent is None else spec.agent(model)


def make_exact_belief(name: str, model: Any) -> Any:
    """The exact initial belief of ``name`` for ``model`` (its ``exact_belief`` hook).

    Raises:
      ValueError: when ``name`` has no such hook, listing the names that have one.
    """
    return _hook(name, "exact_belief", "exact belief")(model)


def list_exact_belief_envs() -> list[str]:
    """Sorted registered names that have an exact-belief hook."""
    return _names_with("exact_belief")


def list_knowledge_envs() -> list[str]:
    """Sorted registered names that have a domain-knowledge hook."""
    return _names_with("knowledge")


def list_envs() -> list[str]:
    """Sorted registered names (patterns shown with their fields)."""
    return sorted(_ENVS)
