"""Counting the XLA programs a solve builds.

JAX reports every program it builds through ``jax.monitoring``: one
``/jax/core/compile/backend_compile_duration`` span per program, whether XLA
compiles it or the persistent compilation cache supplies it (then a
``/jax/compilation_cache/cache_hits`` event comes with it). A
:class:`CompileCount` counts both while it is open, per jitted function, so
a solver can report how many programs it waited for (``info["programs"]``,
``info["programs_cached"]`` in :func:`~pomdpjax.solvers.pbvi.pbvi`'s result)
and a test can bound them.
"""
from __future__ import annotations

import threading
from collections import Counter
from typing import Any

import jax

__all__ = ["CompileCount", "PROGRAM_EVENT", "CACHE_HIT_EVENT"]

#: The span JAX records once per program built (compiled or loaded from the cache).
PROGRAM_EVENT = "/jax/core/compile/backend_compile_duration"
#: The event JAX records once per program loaded from the persistent cache.
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"

_LOCK = threading.Lock()
_OPEN: list = []                      # the open counters
_REGISTERED = {"done": False}


def _on_duration(event: str, duration: float, **kw: Any) -> None:
    if event != PROGRAM_EVENT or not _OPEN:
        return
    name = str(kw.get("fun_name", "?"))
    with _LOCK:
        for c in _OPEN:
            c._programs[name] += 1
            c._seconds += float(duration)


def _on_event(event: str, **_: Any) -> None:
    if event != CACHE_HIT_EVENT or not _OPEN:
        return
    with _LOCK:
        for c in _OPEN:
            c._hits += 1


def _register() -> None:
    with _LOCK:
        if _REGISTERED["done"]:
            return
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _REGISTERED["done"] = True


class CompileCount:
    """Counts the programs JAX builds while it is open (every thread's).

    Use as a context manager::

        with CompileCount() as cc:
            res = pbvi(model, time_limit=5.0)
        cc.programs, cc.cached, cc.by_function()

    The first counter registers two ``jax.monitoring`` listeners for the rest
    of the process (they do nothing while no counter is open); importing the
    package registers none. Programs served from JAX's in-memory caches (the
    same function, shapes and static arguments called before in the process)
    are not built again and are not counted.
    """

    def __init__(self) -> None:
        self._programs: Counter = Counter()
        self._hits = 0
        self._seconds = 0.0
        self._open = False

    def __enter__(self) -> "CompileCount":
        _register()
        with _LOCK:
            _OPEN.append(self)
        self._open = True
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Stops counting (the counts stay as they were)."""
        if self._open:
            with _LOCK:
                _OPEN.remove(self)
            self._open = False

    @property
    def programs(self) -> int:
        """Programs built: compiled by XLA or loaded from the persistent cache."""
        return int(sum(self._programs.values()))

    @property
    def cached(self) -> int:
        """Of :attr:`programs`, those loaded from the persistent compilation cache."""
        return int(self._hits)

    @property
    def compiled(self) -> int:
        """Of :attr:`programs`, those XLA compiled (``programs - cached``)."""
        return self.programs - self.cached

    @property
    def seconds(self) -> float:
        """Seconds inside the program-building spans (XLA's compile or the
        cache's load; tracing and lowering not included)."""
        return float(self._seconds)

    def by_function(self) -> dict[str, int]:
        """``{jitted function name: programs built}``, most first."""
        return dict(self._programs.most_common())
