"""Process and device settings for programs that run pomdpjax (the command line,
the benchmarks, a notebook that wants them).

Nothing here runs on import: a library must not change the process it is
imported into, so ``import pomdpjax`` sets no flag, starts no thread and pins no
core. A program calls what it wants at its start, before JAX's first
computation (XLA reads its flags and sizes its thread pool when JAX creates its
CPU backend)::

    import pomdpjax
    from pomdpjax import runtime

    runtime.xla_cpu_defaults()        # XLA:CPU compiler settings (small loops)
    runtime.tune_allocator()          # keep freed malloc blocks for reuse (glibc)
    runtime.configure_host_devices()  # one XLA CPU device per core (the main job)
    pomdpjax.enable_compilation_cache()  # persistent compilation cache (any time)

What each does, its default and why is in its docstring; ``python -m pomdpjax``
calls :func:`xla_cpu_defaults`, :func:`tune_allocator`, and, for ``eval``,
:func:`use_cores` / :func:`configure_host_devices` and
:func:`enable_compilation_cache`.

Environment variables: ``POMDPJAX_XLA_DEFAULTS=0`` makes :func:`xla_cpu_defaults`
a no-op, ``POMDPJAX_ALLOCATOR=default`` does the same for :func:`tune_allocator`,
``POMDPJAX_CACHE_DIR`` sets :func:`default_cache_dir`.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import sys
from pathlib import Path

import numpy as np

__all__ = [
    "available_cores", "use_cores", "configure_host_devices", "DEVICE_FLAG",
    "compile_small_loops", "SMALL_LOOP_BYTES", "prefer_wide_vectors", "xla_cpu_defaults",
    "default_cache_dir", "enable_compilation_cache", "compilation_cache_on", "tune_allocator",
    "backends_initialized",
]

#: The ``XLA_FLAGS`` entry that sets the number of XLA CPU devices.
DEVICE_FLAG = "--xla_force_host_platform_device_count"
_DEVICE_FLAG = DEVICE_FLAG
_EXTRA_FLAG = "--xla_backend_extra_options"
_SMALL_LOOP_KEY = "xla_cpu_small_while_loop_byte_threshold"
#: The default of :func:`compile_small_loops`: loops touching fewer bytes are
#: compiled as one function (see there for why this value).
SMALL_LOOP_BYTES = 10_000
_VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
#: Environment variable that turns :func:`xla_cpu_defaults` off (``0``).
XLA_DEFAULTS_ENV = "POMDPJAX_XLA_DEFAULTS"


# --------------------------------------------------------------------------- cores, devices, XLA

def available_cores() -> int:
    """CPU cores this process may run on (respects ``taskset`` / cgroups affinity)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def backends_initialized() -> bool:
    """Whether JAX has created its backends (after which XLA flags are read)."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved: assume the worst
        return False


def use_cores(count: int) -> list[int] | None:
    """Run this process (and every thread it starts later) on ``count`` of the
    cores it may use now: the first ``count`` of its affinity set.

    Why: XLA's CPU runtime hands independent operations of one program to a
    thread pool sized by the cores it sees. Tree search and PBVI run long chains of
    small operations (a simulation's descent is ~30 fused loops over a few hundred
    bytes), and there the hand-offs cost more than the second core gives: PO-UCT
    at batch 1 runs about twice as fast on one core as on two, and POMCP at batch
    1,000 faster as one program per core than as one program over both
    (BENCHMARKS.md has the figures). Programs of larger operations (PBVI's backups on TagAvoid or
    RockSample_7_8) do gain from the pool. To use every core, give each its own device
    (:func:`configure_host_devices`) and its own episodes, as ``run_batch`` does.

    Like :func:`configure_host_devices`, this must run before JAX creates its CPU
    backend (the thread pool is sized then); it also works later, but the pool's
    existing threads keep their cores, so a warning is issued.

    Args:
      count: cores wanted (> 0); more than :func:`available_cores` keeps them all.

    Returns:
      The cores now in use, or ``None`` where the platform cannot set affinity.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or int(count) <= 0:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - non-Linux
        return None
    if backends_initialized():
        import warnings

        warnings.warn("use_cores: JAX's CPU backend already exists; its thread pool keeps "
                      "the cores it started with. Call use_cores before the first "
                      "computation.", RuntimeWarning, stacklevel=2)
    cores = sorted(os.sched_getaffinity(0))[:int(count)]
    os.sched_setaffinity(0, cores)
    return cores


def configure_host_devices(count: int | None = None) -> int | None:
    """Ask XLA for ``count`` CPU devices (default: one per available core).

    Sets ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS`` unless the user
    already set it there. XLA reads the flag when JAX creates its CPU backend (the
    first computation, device query or array), so this must run before that; if the
    backend already exists nothing is changed.

    Args:
      count: devices wanted (> 0), or ``None`` for :func:`available_cores`.

    Returns:
      The device count now requested in ``XLA_FLAGS``, or ``None`` when the user's
      own flag is kept or the backend was already created.
    """
    if count is not None and int(count) <= 0:
        raise ValueError(f"count must be a positive integer, got {count}")
    flags = os.environ.get("XLA_FLAGS", "")
    if _DEVICE_FLAG in flags and count is None:
        return None
    if backends_initialized():
        return None
    n = int(count) if count is not None else available_cores()
    flags = re.sub(rf"{_DEVICE_FLAG}=\S*", "", flags).strip()
    os.environ["XLA_FLAGS"] = f"{flags} {_DEVICE_FLAG}={n}".strip()
    return n


def compile_small_loops(threshold_bytes: int = SMALL_LOOP_BYTES) -> bool:
    """Ask XLA's CPU compiler to emit every ``while`` loop that reads and writes
    fewer than ``threshold_bytes`` bytes as one compiled function.

    Why: by default XLA's CPU runtime runs a loop body as a sequence of kernels
    ("thunks"), dispatching each one on every trip. A tree-search simulation is a
    chain of such trips over a few hundred bytes (a descent step is ~30 kernels),
    so at batch 1 the dispatch, not the arithmetic, sets the speed. XLA's
    small-while-loop pass compiles a small loop, body and all, into one function
    instead: tree search at batch 1 runs about 2.5x faster on Tiger and 1.5x on
    RockSample(7,8) (BENCHMARKS.md). Why 10 kB: 100 kB gives the same tree-search
    speeds but slows PBVI on TagAvoid (loops over its larger arrays lose XLA's
    thread pool), 1 MB slows Tiger at batch 1,000 (vmapped loops are better left
    to the thunk runtime), and at 1 kB the gain is mostly gone.

    :func:`xla_cpu_defaults` calls it (the command line does, at its start). It
    sets ``xla_backend_extra_options`` in ``XLA_FLAGS``, read
    when JAX creates its CPU backend, so it has no effect once a computation has
    run; a user's own ``xla_backend_extra_options`` is kept as it is. Results do
    not change, only how loops are compiled (GPU backends ignore the option).

    Args:
      threshold_bytes: positive byte count.

    Returns:
      ``True`` when the flag was set now; ``False`` when the user's flag is kept
      or the backend already exists.
    """
    if isinstance(threshold_bytes, bool) or int(threshold_bytes) <= 0:
        raise ValueError(f"threshold_bytes must be a positive integer, got {threshold_bytes!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if _EXTRA_FLAG in flags or backends_initialized():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_EXTRA_FLAG}={_SMALL_LOOP_KEY}={int(threshold_bytes)}".strip()
    return True


def _cpu_has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def _jaxlib_knows_vector_flag() -> bool:
    # an XLA_FLAGS entry the library does not know aborts the process, so the
    # flag is only set on the jaxlib line it was measured with (0.10 and later)
    try:
        import jaxlib

        major, minor = (int(x) for x in jaxlib.__version__.split(".")[:2])
    except Exception:  # noqa: BLE001 - unknown version string: do not risk it
        return False
    return (major, minor) >= (0, 10)


def prefer_wide_vectors(width: int = 512) -> bool:
    """Ask XLA's CPU compiler to vectorise with ``width``-bit registers (AVX-512)
    instead of its default 256. Opt-in: not part of :func:`xla_cpu_defaults`.

    Batched tree search gains about 1.2x on Tiger with 512 bits, but with jaxlib
    0.10.2 the flag breaks vmapped MJX physics: the search3d-mjx-small episodes of
    ``benchmarks/search3d.py --mjx small`` crash the process (segmentation fault)
    at a batch of 50 and return wrong episodes at 100, where 256 bits run them
    correctly. Set it only for programs checked against the default width.

    Set only when the CPU has AVX-512, JAX's backend does not exist yet, the user
    has not set ``--xla_cpu_prefer_vector_width`` and jaxlib is 0.10 or later (an
    unknown ``XLA_FLAGS`` entry aborts the process, so older releases are left
    alone).

    Args:
      width: 128, 256 or 512.

    Returns:
      ``True`` when the flag was set now.
    """
    if width not in (128, 256, 512):
        raise ValueError(f"width must be 128, 256 or 512 bits, got {width!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if (_VECTOR_FLAG in flags or backends_initialized() or not _cpu_has_avx512()
            or not _jaxlib_knows_vector_flag()):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_VECTOR_FLAG}={int(width)}".strip()
    return True


def xla_cpu_defaults() -> bool:
    """The XLA:CPU settings that programs running pomdpjax use:
    :func:`compile_small_loops` (not :func:`prefer_wide_vectors`, which breaks
    vmapped MJX physics).

    Importing :mod:`pomdpjax` sets nothing; ``python -m pomdpjax`` and the
    benchmarks call this at their start, and a script or notebook may call it
    before its first JAX computation (afterwards it changes nothing). Results do
    not change, only speed. ``POMDPJAX_XLA_DEFAULTS=0`` in the environment turns
    it into a no-op.

    Example::

        import pomdpjax
        pomdpjax.runtime.xla_cpu_defaults()   # before the first computation

    Returns:
      whether any flag was set now.
    """
    if os.environ.get(XLA_DEFAULTS_ENV, "1").strip() == "0":
        return False
    return compile_small_loops()


def default_cache_dir() -> Path:
    """``$POMDPJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/pomdpjax/jax``, else
    ``~/.cache/pomdpjax/jax``."""
    env = os.environ.get("POMDPJAX_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "pomdpjax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Switch on JAX's persistent compilation cache in ``path`` (default
    :func:`default_cache_dir`).

    Every compiled program is then written to the cache, however quick its
    compilation, and a later process that compiles the same program (same
    function, shapes, settings, devices, jax version) loads it instead: a
    second run of the same evaluation or solver skips most of its compile time.
    It may be called at any time; programs compiled before the call are not
    cached. ``python -m pomdpjax`` calls it unless given ``--no-cache``.

    Example::

        import pomdpjax
        pomdpjax.enable_compilation_cache()          # ~/.cache/pomdpjax/jax
        pomdpjax.enable_compilation_cache("/tmp/jc")  # or a folder of your own

    Returns:
      the cache directory (created if missing).

    Raises:
      OSError: the directory cannot be created.
    """
    import jax

    p = Path(path) if path is not None else default_cache_dir()
    p.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(p))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return p


def compilation_cache_on() -> bool:
    """Whether JAX's persistent compilation cache is switched on (a directory set)."""
    import jax

    return bool(jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir)


# --------------------------------------------------------------------------- allocator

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
    is faulted in page by page at each use (PBVI's belief buffers on
    RockSample_7_8, for one; BENCHMARKS.md has the figures). Raising the mmap
    threshold to ``mmap_threshold`` bytes and the trim threshold to
    ``trim_threshold`` keeps those blocks in the heap; the process keeps its
    peak memory instead of returning it to the system.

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
