"""Process settings for programs that run pomdpjax (the CLI, the benchmarks).

Nothing here runs on import: a library must not change the process it is
imported into. A program calls :func:`tune_allocator` once, at its start.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_allocator"]

# glibc's mallopt parameters
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

#: Environment variable that turns :func:`tune_allocator` off (``default``).
ALLOCATOR_ENV = "POMDPJAX_ALLOCATOR"

_tuned = False


def tune_allocator(mmap_threshold: int = 1 << 30, trim_threshold: int = 1 << 31) -> bool:
    """Keep freed memory in the process for reuse (glibc ``malloc`` on Linux).

    XLA:CPU allocates every output and temporary buffer with ``malloc``.
    glibc serves blocks above its mmap threshold (at most 32 MiB by default)
    with fresh ``mmap`` pages and unmaps them on ``free``, so every such buffer
    is faulted in page by page at each use: building PBVI's 1,600 x 12,800
    belief buffer for RockSample_7_8 (82 MB) took 33-43 ms, and 4.3-4.9 ms
    once this has run and a first run has grown the heap (2026-12-22, a
    2-core host). Raising the mmap threshold to ``mmap_threshold`` bytes and
    the trim threshold to ``trim_threshold`` keeps those blocks in the heap;
    the process keeps its peak memory instead of returning it to the system.
    Measured on RockSample_7_8 (seeds 0-9, warm, two processes alternating
    seed by seed): the sum of the times to SARSOP's 1 s bound 10.60 -> 9.48 s,
    and CPU time 17.1 -> 15.2 s.

    Called by ``python -m pomdpjax`` and ``benchmarks/``; a notebook may call
    it once at its top. A no-op returning False off glibc, where it was
    already applied (True then), or where the environment variable
    ``POMDPJAX_ALLOCATOR`` is ``default``.

    Returns:
      whether the settings are in effect.
    """
    global _tuned
    if _tuned:
        return True
    if os.environ.get(ALLOCATOR_ENV, "").strip().lower() == "default":
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):      # musl and others: no mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    clamp = lambda v: int(min(max(int(v), 0), 2**31 - 1))
    ok = (mallopt(_M_MMAP_THRESHOLD, clamp(mmap_threshold)) == 1
          and mallopt(_M_TRIM_THRESHOLD, clamp(trim_threshold)) == 1)
    _tuned = bool(ok)
    return _tuned
