"""What the two nodes share: importing rospy, reading and checking private parameters,
and the process settings of a program that runs pomdpjax."""
from __future__ import annotations

import math
import os
import sys
from typing import Any, Callable, NamedTuple

__all__ = ["DEBIAN_DIST_PACKAGES", "import_rospy", "Param", "ParamError", "read_params",
           "prepare_process", "module_paths", "EXIT_OK", "EXIT_NO_OBSERVATION", "EXIT_BAD_PARAMS"]

#: Where Debian's ``python3-rospy`` and ``python3-std-msgs`` install their modules.
DEBIAN_DIST_PACKAGES = "/usr/lib/python3/dist-packages"

EXIT_OK = 0              #: the episode ended (terminal state, max_steps) or ROS shut down
EXIT_NO_OBSERVATION = 1  #: the agent got no observation after all its re-publications
EXIT_BAD_PARAMS = 2      #: a parameter was missing, unknown or invalid (nothing was published)


def import_rospy() -> tuple[Any, Any]:
    """``(rospy, std_msgs.msg.String)``.

    Where rospy is not on ``sys.path`` (a virtual environment that does not see the
    distribution's packages), Debian's :data:`DEBIAN_DIST_PACKAGES` is appended to
    the *end* of ``sys.path`` and the import retried, so the environment's own
    packages (numpy, jax) still win over the distribution's.

    Raises:
      ImportError: rospy or std_msgs cannot be imported either way.
    """
    try:
        import rospy
    except ImportError:
        if DEBIAN_DIST_PACKAGES in sys.path or not os.path.isdir(DEBIAN_DIST_PACKAGES):
            raise
        sys.path.append(DEBIAN_DIST_PACKAGES)
        import rospy
    from std_msgs.msg import String

    return rospy, String


class ParamError(ValueError):
    """A private parameter is unknown, of the wrong type or out of range."""


class Param(NamedTuple):
    """One private parameter: ``~name``, its default and a check returning the value
    or raising ``ValueError`` with what was expected."""

    name: str
    default: Any
    check: Callable[[Any], Any]
    doc: str


def positive_int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise ValueError(f"expected a positive integer, got {v!r}")
    return v


def non_negative_int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"expected an integer >= 0, got {v!r}")
    return v


def integer(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"expected an integer, got {v!r}")
    return v


def positive_float(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"expected a positive number of seconds, got {v!r}")
    return float(v)


def text(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"expected a string, got {v!r}")
    return v


def topic(v: Any) -> str:
    if not isinstance(v, str) or not v or any(c.isspace() for c in v):
        raise ValueError(f"expected a topic name, got {v!r}")
    return v


def mapping(v: Any) -> dict:
    if not isinstance(v, dict):
        raise ValueError(f"expected a mapping of settings (YAML such as "
                         f"'{{num_sims: 100}}'), got {v!r}")
    return dict(v)


def int_list(v: Any) -> list[int]:
    if not isinstance(v, list) or any(isinstance(x, bool) or not isinstance(x, int) or x < 0
                                       for x in v):
        raise ValueError(f"expected a list of integers >= 0 (YAML such as '[3, 7]'), got {v!r}")
    return list(v)


def read_params(rospy: Any, params: tuple[Param, ...]) -> dict:
    """The node's private parameters ``~name`` (absent ones take their default), checked.

    Raises:
      ParamError: a private parameter the node does not take (a misspelt name), or one
        whose value fails its check; the message names ``~name``.
    """
    prefix = rospy.get_name().rstrip("/") + "/"
    names = {p.name for p in params}
    for full in sorted(rospy.get_param_names()):
        if full.startswith(prefix):
            name = full[len(prefix):].split("/")[0]
            if name not in names:
                raise ParamError(f"parameter ~{name}: unknown; this node takes "
                                 f"{', '.join('~' + n for n in sorted(names))}")
    out = {}
    for p in params:
        value = rospy.get_param("~" + p.name, p.default)
        try:
            out[p.name] = p.check(value)
        except ValueError as e:
            raise ParamError(f"parameter ~{p.name}: {e}") from None
    return out


def module_paths(rospy: Any) -> str:
    """Where numpy, jax and rospy were imported from (the node logs it at start:
    numpy and jax must be the environment's own, rospy may be the distribution's)."""
    import jax
    import numpy

    return (f"modules: numpy {numpy.__file__}, jax {jax.__file__}, rospy {rospy.__file__}")


def prepare_process() -> None:
    """The process settings the command line applies (:mod:`pomdpjax.runtime`):
    XLA:CPU defaults, the allocator, and the persistent compilation cache in
    :func:`pomdpjax.runtime.default_cache_dir` (``POMDPJAX_CACHE_DIR``), so a node
    started again loads its compiled programs instead of compiling them."""
    from pomdpjax import runtime

    runtime.xla_cpu_defaults()
    runtime.tune_allocator()
    try:
        runtime.enable_compilation_cache()
    except OSError:  # an unwritable cache folder: compile every time
        pass
