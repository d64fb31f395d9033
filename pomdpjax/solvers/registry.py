"""The solver registry: ``pomdpjax.make_solver(name, model, settings)``.

A registered solver is a :class:`SolverSpec`: its factory ``factory(model, cfg) ->
Planner`` (``cfg`` the typed config of :mod:`pomdpjax.solvers.settings`), its
declared settings, and what it needs and accepts (a particle belief, a rollout
policy, an enumerable model, an offline solve). The command line builds its flags,
checks and ``eval --list`` from these entries; nothing about a solver is listed
elsewhere.

Example::

    import pomdpjax as pj
    planner = pj.make_solver("pouct", pj.make("tiger"), {"num_sims": 500})
    pj.solvers.registry.solver_spec("pouct").settings      # the declared settings
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

from pomdpjax.solvers.settings import Setting, SettingsError, resolve, settings_table

__all__ = ["SolverSpec", "register_solver", "make_solver", "list_solvers", "solver_spec",
           "solver_config", "describe_solvers", "SettingsError"]


@dataclasses.dataclass(frozen=True)
class SolverSpec:
    """A registered solver.

    Attributes:
      name: lower-case registry name.
      factory: ``(model, cfg) -> Planner``; ``cfg`` is the solver's typed config.
      settings: the declared :class:`~pomdpjax.solvers.settings.Setting` tuple.
      description: one line.
      kind: ``"online"`` (plans at every step) or ``"offline"`` (solves the model
        first, then acts on its policy).
      particle_belief: needs a :class:`~pomdpjax.beliefs.Particles` belief.
      rollout: rolls out with a policy (accepts the environments' domain knowledge).
      tree: searches a tree (accepts ``reuse_tree`` / ``max_obs``; needs discrete
        actions and observation keys).
      enumerable: needs a tabular model (``as_tabular()``).
      solve: for offline solvers, ``(model, cfg) -> OfflineResult`` (the factory
        then acts greedily on its policy).
      timed: for solvers that can plan by wall-clock time, ``(model, cfg,
        seconds) -> TimedPlanner`` (``cfg.num_sims`` caps a step's simulations).
    """

    name: str
    factory: Callable[[Any, Any], Any]
    settings: tuple[Setting, ...] = ()
    description: str = ""
    kind: str = "online"
    particle_belief: bool = False
    rollout: bool = False
    tree: bool = False
    enumerable: bool = False
    solve: Callable[[Any, Any], Any] | None = None
    timed: Callable[[Any, Any, float], Any] | None = None

    def config(self, given: Mapping[str, Any] | None = None) -> Any:
        """The validated, complete config from ``given`` (see :func:`solver_config`)."""
        return resolve(self.name, self.settings, given)

    @property
    def setting_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings)


_SOLVERS: dict[str, SolverSpec] = {}


def register_solver(name: str, factory: Callable[[Any, Any], Any],
                    settings: tuple[Setting, ...] = (), **spec: Any) -> SolverSpec:
    """Register ``factory`` under ``name`` with its declared ``settings``.

    ``spec`` takes the other :class:`SolverSpec` fields (``description``,
    ``kind``, ``particle_belief``, ``rollout``, ``tree``, ``enumerable``,
    ``solve``, ``timed``). A user's own solver with no settings needs only a factory
    ``(model, cfg) -> Planner``. Returns the entry.
    """
    if not callable(factory):
        raise TypeError(f"factory must be callable (model, cfg) -> Planner, got {factory!r}")
    entry = SolverSpec(name.lower(), factory, tuple(settings), **spec)
    if entry.kind not in ("online", "offline"):
        raise ValueError(f"kind must be 'online' or 'offline', got {entry.kind!r}")
    _SOLVERS[entry.name] = entry
    return entry


def solver_spec(name: str) -> SolverSpec:
    """The registry entry ``name``; an unknown name lists the valid ones."""
    key = str(name).lower()
    if key not in _SOLVERS:
        import difflib

        near = difflib.get_close_matches(key, list(_SOLVERS), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"unknown solver {name!r}; valid names: {', '.join(list_solvers())}"
                         f"{hint}")
    return _SOLVERS[key]


def solver_config(name: str, settings: Mapping[str, Any] | None = None) -> Any:
    """The typed config of solver ``name`` from ``settings`` (absent ones default).

    Raises:
      ValueError: an unknown solver, or a
        :class:`~pomdpjax.solvers.settings.SettingsError` for an unknown or
        invalid setting (naming it and what was expected).
    """
    return solver_spec(name).config(settings)


def make_solver(name: str, model: Any, settings: Mapping[str, Any] | None = None) -> Any:
    """Build the planner ``name`` for ``model`` from its ``settings``.

    Args:
      name: a registered solver (:func:`list_solvers`).
      model: the agent's model.
      settings: a mapping of the solver's settings (``eval --list`` or
        :func:`describe_solvers` shows them with their defaults); a value of
        ``None`` means "the default".

    Raises:
      ValueError: unknown solver; :class:`~pomdpjax.solvers.settings.SettingsError`
        (a ``ValueError``) for an unknown, misspelt or invalid setting.
    """
    spec = solver_spec(name)
    return spec.factory(model, spec.config(settings))


def list_solvers() -> list[str]:
    """Sorted registered solver names."""
    return sorted(_SOLVERS)


def describe_solvers() -> str:
    """Every solver's settings table (what ``eval --list`` prints)."""
    return "\n\n".join(settings_table(s.name, s.settings, s.description)
                       for s in (_SOLVERS[n] for n in list_solvers()))


def _random(model, cfg):
    from pomdpjax.policies import random_policy

    return random_policy()


register_solver("random", _random, (),
                description="uniform over the legal actions (a baseline)")
