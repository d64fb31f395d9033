"""Typed solver settings: what a solver accepts, checked before it is built.

Every registered solver declares its settings as a tuple of :class:`Setting`
(name, type, default, range, help). :func:`resolve` turns a user's mapping into a
complete, validated config (a frozen, typed dataclass made from the declaration):
an unknown or misspelt name is an error listing the valid ones with a "did you
mean"; a value of the wrong type or outside its range is an error naming the
setting and what was expected. The command line builds its flags, its ``--help``
defaults and ``eval --list``'s tables from the same declarations.

Example::

    from pomdpjax.solvers.settings import Setting, make_config_type, resolve

    SETTINGS = (Setting("num_sims", int, 1000, "simulations per step", minimum=1),)
    cfg = resolve("mysolver", SETTINGS, {"num_sims": 200})
    cfg.num_sims            # 200
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from typing import Any, Callable, Mapping, Sequence

__all__ = ["Setting", "SettingsError", "resolve", "make_config_type", "settings_table",
           "describe_default", "flag_help"]

#: Names users reach for that mean one of the settings (for "did you mean").
SYNONYMS = {
    "sims": "num_sims", "simulations": "num_sims", "n_sims": "num_sims",
    "num_simulations": "num_sims", "depth": "max_depth", "c": "exploration_const",
    "ucb_c": "exploration_const", "exploration_constant": "exploration_const",
    "particles": "max_beliefs", "num_particles": "max_beliefs", "timeout": "time_limit",
    "planning_time": "time_limit", "gamma": "discount",
}


class SettingsError(ValueError):
    """A solver setting is unknown, of the wrong type or out of range."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """One solver setting.

    Attributes:
      name: the setting's name (snake_case; the command line's flag is
        ``--name-with-dashes``).
      type: ``int``, ``float``, ``bool``, ``str`` or ``callable`` (a Python
        function, e.g. a rollout policy: not settable from the command line).
      default: the value used when the setting is absent; ``None`` means "derived"
        (``auto_doc`` says from what).
      help: one line on what it does.
      minimum, maximum: inclusive bounds for numbers (``None``: unbounded);
        ``exclusive_minimum`` makes ``minimum`` exclusive.
      choices: allowed values of a ``str`` setting.
      auto_doc: what a ``None`` default means (shown in tables and ``--help``).
      cli: whether the command line offers a flag for it.
    """

    name: str
    type: Any
    default: Any
    help: str
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    choices: tuple | None = None
    auto_doc: str = ""
    cli: bool = True

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def expected(self) -> str:
        """What a valid value is, in words (for error messages and tables)."""
        if self.type is callable:
            return "a function"
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        word = {int: "an integer", float: "a number", bool: "true or false",
                str: "a string"}[self.type]
        lo, hi = self.minimum, self.maximum
        if hi is None and ((lo == 0 and self.exclusive_minimum) or
                           (lo == 1 and self.type is int and not self.exclusive_minimum)):
            return f"a positive {'integer' if self.type is int else 'number'}"
        if lo is not None and hi is not None:
            return f"{word} in {'(' if self.exclusive_minimum else '['}{lo:g}, {hi:g}]"
        if lo is not None:
            return f"{word} {'>' if self.exclusive_minimum else '>='} {lo:g}"
        if hi is not None:
            return f"{word} <= {hi:g}"
        return word

    def check(self, value: Any, solver: str, label: str | None = None) -> Any:
        """``value`` converted to the setting's type; :class:`SettingsError` otherwise.

        ``None`` stands for "not given" and gives the default. Strings are
        converted the way a config file or a flag gives them (``"200"`` for an
        ``int``); a bool is never taken for a number, nor a fraction for an int.
        ``label`` names the setting in the error (default: ``solver setting 'name'``;
        the command line passes its flag).
        """
        if value is None:
            return self.default
        where = label or f"{solver} setting {self.name!r}"
        if self.type is callable:
            if not callable(value):
                raise SettingsError(f"{where} must be a function, got {value!r}")
            return value
        v = _convert(self.type, value)
        if v is None:
            raise SettingsError(f"{where} must be {self.expected()}, got {value!r}")
        if self.choices is not None and v not in self.choices:
            raise SettingsError(f"{where} must be {self.expected()}, got {value!r}")
        if self.type in (int, float) and not _in_range(self, v):
            raise SettingsError(f"{where} must be {self.expected()}, got {value!r}")
        return v


def _convert(kind: Any, value: Any) -> Any:
    """``value`` as ``kind``, or ``None`` when it is not one."""
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        return None
    if kind is str:
        return value if isinstance(value, str) else None
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        try:
            value = float(value) if kind is float else int(value)
        except ValueError:
            return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f):
        return None
    if kind is int:
        return int(f) if f == int(f) else None
    return f


def _in_range(s: Setting, v: float) -> bool:
    if s.minimum is not None and (v < s.minimum or (s.exclusive_minimum and v == s.minimum)):
        return False
    return s.maximum is None or v <= s.maximum


def _suggest(name: str, valid: Sequence[str]) -> str:
    near = difflib.get_close_matches(name, valid, n=1, cutoff=0.6)
    if not near and SYNONYMS.get(name) in valid:
        near = [SYNONYMS[name]]
    return f"; did you mean {near[0]!r}?" if near else ""


@functools.lru_cache(maxsize=None)
def make_config_type(solver: str, settings: tuple[Setting, ...]) -> type:
    """A frozen dataclass with one typed field per setting (and its default)."""
    fields = [(s.name, Any if s.type is callable else s.type,
               dataclasses.field(default=s.default)) for s in settings]
    cls = dataclasses.make_dataclass(f"{solver.title().replace('-', '')}Config", fields,
                                     frozen=True)
    cls.__doc__ = f"The settings of solver {solver!r}: " + ", ".join(s.name for s in settings)
    return cls


def resolve(solver: str, settings: tuple[Setting, ...], given: Mapping[str, Any] | None) -> Any:
    """The complete, validated config of ``solver`` from the user's ``given`` mapping.

    Raises:
      SettingsError: for an unknown name (listing the valid ones, with a "did you
        mean"), a value of the wrong type or out of range.
    """
    given = dict(given or {})
    by_name = {s.name: s for s in settings}
    for name in given:
        if name not in by_name:
            valid = ", ".join(sorted(by_name)) or "none"
            raise SettingsError(f"unknown setting {name!r} for solver {solver!r}"
                                f"{_suggest(str(name), list(by_name))} (its settings: {valid})")
    values = {s.name: s.check(given.get(s.name), solver) for s in settings}
    return make_config_type(solver, settings)(**values)


def describe_default(s: Setting) -> str:
    """The default in words: the value, or what a derived (``None``) default is."""
    if s.default is None:
        return s.auto_doc or "none"
    if s.type is float:
        return f"{s.default:g}"
    return str(s.default).lower() if s.type is bool else str(s.default)


def settings_table(solver: str, settings: tuple[Setting, ...], description: str = "") -> str:
    """A plain-text table of ``solver``'s settings: name, default, valid values, help."""
    head = f"{solver}" + (f": {description}" if description else "")
    if not settings:
        return head + "\n  (no settings)"
    rows = [(s.name if s.cli else s.name + " (Python only)", describe_default(s), s.expected(),
             s.help) for s in settings]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [head] + [f"  {a:<{w[0]}}  {b:<{w[1]}}  {c:<{w[2]}}  {d}" for a, b, c, d in rows]
    return "\n".join(lines)


def flag_help(specs: Sequence[Any], name: str) -> str:
    """``--help`` text of the flag for setting ``name`` across solver ``specs``
    (objects with ``name`` and ``settings``): its help and each solver's default."""
    uses = [(spec.name, s) for spec in specs for s in spec.settings if s.name == name]
    text = uses[0][1].help
    described = [(solver, describe_default(s)) for solver, s in uses]
    if len({d for _, d in described}) == 1:
        return f"{text} (default: {described[0][1]})"
    return f"{text} (default: " + "; ".join(f"{solver} {d}" for solver, d in described) + ")"
