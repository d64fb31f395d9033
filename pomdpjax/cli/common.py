"""What the ``eval`` and ``solve`` commands share: errors, argument types, model
loading (registry names, model files, ``module:factory`` import paths) and the
solver-setting flags built from the solver registry."""
from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import sys
from typing import Any, Callable, Sequence

__all__ = ["UsageError", "int_arg", "positive_float", "is_file_env", "is_import_path",
           "load_model", "add_setting_flags", "given_settings", "solver_config",
           "use_compilation_cache"]

_IMPORT_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


class UsageError(Exception):
    """A user error: reported in one line, exit status 2."""


def int_arg(name: str, minimum: int = 1) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum``, with a message naming ``name``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}")
        if v < minimum:
            want = "a positive integer" if minimum == 1 else f">= {minimum}"
            raise argparse.ArgumentTypeError(f"{name} must be {want}, got {v}")
        return v

    return parse


def positive_float(name: str) -> Callable[[str], float]:
    """An argparse type: a finite number > 0, with a message naming ``name``."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {text!r}")
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {text}")
        return v

    return parse


def is_file_env(name: str) -> bool:
    """``name`` designates a model file (:func:`pomdpjax.models.io.is_model_path`)."""
    from pomdpjax.models.io import is_model_path

    return is_model_path(name)


def is_import_path(name: str) -> bool:
    """``name`` is ``package.module:function`` (a user's model factory)."""
    return bool(_IMPORT_PATH.match(name)) and not is_file_env(name)


def _import_factory(path: str) -> Callable[[], Any]:
    module_name, attr = path.split(":")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())           # the user's own modules, as `python -m` sees them
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise UsageError(f"--env {path}: cannot import {module_name}: {e}")
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise UsageError(f"--env {path}: {module_name} has no function {attr}")
    return fn


def _from_factory(path: str) -> tuple[Any, Any]:
    """``(model, belief or None)`` from a user's ``module:factory``."""
    from pomdpjax.models.base import POMDP

    out = _import_factory(path)()
    model, belief = (out if isinstance(out, tuple) and len(out) == 2 else (out, None))
    if not isinstance(model, POMDP):
        raise UsageError(f"--env {path}: the factory must return a pomdpjax model (a POMDP) or "
                         f"a (model, belief) pair, got {type(model).__name__}")
    return model, belief


def load_model(name: str, renormalize: bool = False) -> tuple[Any, Any]:
    """``(model, belief)`` for a registry name, a model file or ``module:factory``.

    ``belief`` is ``None`` (the registry's default belief applies), a belief, or a
    function ``(key, model) -> belief`` returned by a user's factory. Errors are
    :class:`UsageError` naming ``--env``.
    """
    if is_import_path(name):
        return _from_factory(name)
    if is_file_env(name):
        if not os.path.isfile(name):
            raise UsageError(f"--env: file not found: {name}")
        from pomdpjax.models import io as model_io

        try:
            return model_io.load_model(name, renormalize=renormalize), None
        except (ValueError, OSError) as e:
            raise UsageError(f"--env: cannot read {name}: {e}")
    from pomdpjax import envs

    try:
        return envs.make(name), None
    except ValueError as e:
        raise UsageError(f"--env: {e}")


def check_env_name(name: str) -> None:
    """Fail fast (before devices or processes are set up) on a bad ``--env``."""
    if is_import_path(name):
        _import_factory(name)
        return
    if is_file_env(name):
        if not os.path.isfile(name):
            raise UsageError(f"--env: file not found: {name}")
        return
    from pomdpjax.envs import registry

    try:
        registry._lookup(name)
    except ValueError as e:
        raise UsageError(f"--env: {e}")


def _flag_type(setting):
    def parse(text: str):
        from pomdpjax.solvers.settings import SettingsError

        try:
            return setting.check(text, "", label=setting.flag)
        except SettingsError as e:
            raise argparse.ArgumentTypeError(str(e))

    return parse


def add_setting_flags(group: Any, specs: Sequence[Any], skip: Sequence[str] = ()) -> list[str]:
    """Add one flag per command-line setting of the solver ``specs`` to ``group``
    (a setting shared by several solvers gets one flag; its help lists each
    solver's default). Returns the setting names added."""
    from pomdpjax.solvers.settings import flag_help

    names: list[str] = []
    for spec in specs:
        for s in spec.settings:
            if s.cli and s.name not in names and s.name not in skip:
                names.append(s.name)
                kw = ({"action": argparse.BooleanOptionalAction} if s.type is bool
                      else {"type": _flag_type(s), "metavar": s.name.upper()})
                if s.choices is not None:
                    kw.update(choices=s.choices, metavar="{" + ",".join(s.choices) + "}")
                group.add_argument(s.flag, dest=f"setting_{s.name}", default=None,
                                   help=flag_help(specs, s.name), **kw)
    return names


def given_settings(args: argparse.Namespace, names: Sequence[str]) -> dict:
    """The solver settings given as flags: ``{name: value}``."""
    return {n: getattr(args, f"setting_{n}") for n in names
            if getattr(args, f"setting_{n}", None) is not None}


def solver_config(solver: str, given: dict, source: Callable[[str], str]) -> Any:
    """The typed config of ``solver`` from ``given``; an unknown or invalid setting is
    a :class:`UsageError` whose first word ``source(name)`` says where it came from
    (a flag or the config file)."""
    from pomdpjax.solvers import solver_spec
    from pomdpjax.solvers.settings import SettingsError

    spec = solver_spec(solver)
    by_name = {s.name: s for s in spec.settings}
    checked = {}
    for name, value in given.items():
        if name not in by_name:
            valid = ", ".join(s.name for s in spec.settings if s.cli) or "none"
            raise UsageError(f"{source(name)} does not apply to {spec.name} (its settings: "
                             f"{valid}){_hint(name, spec.setting_names)}")
        try:
            checked[name] = by_name[name].check(value, spec.name, label=source(name))
        except SettingsError as e:
            raise UsageError(str(e))
    return spec.config(checked)


def _hint(name: str, valid: Sequence[str]) -> str:
    from pomdpjax.solvers.settings import _suggest

    return _suggest(name, list(valid))


def use_compilation_cache(cache_dir: str | None) -> None:
    """Switch on the persistent compilation cache for a command; a directory that
    cannot be used is a :class:`UsageError` naming ``--cache-dir``."""
    from pomdpjax import runtime

    try:
        runtime.enable_compilation_cache(cache_dir)
    except OSError as e:
        raise UsageError(f"--cache-dir: cannot use {cache_dir or runtime.default_cache_dir()}: {e}")
