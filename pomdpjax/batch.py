"""Batch evaluation at scale: sharded over local devices, split over processes,
resumable from disk.

This module builds on :mod:`pomdpjax.simulate` (``make_batch_runner``,
``episode_keys``, ``summarize``) and adds what the main job needs:

* **Sharding.** Every chunk's keys are laid out over the local devices of a
  :class:`jax.sharding.Mesh` (``NamedSharding``, axis ``"episodes"``) and each
  device runs the batched episode runner on its own slice (one compiled program per
  device, dispatched asynchronously; see :func:`compile_per_device` for why not a
  single ``shard_map`` program). On a CPU there is one device per core once
  :func:`configure_host_devices` has set ``--xla_force_host_platform_device_count``
  (it must run before JAX creates its backend). Episode ``i`` always uses
  ``fold_in(key, i)``, so sharded and unsharded runs give the same episodes.
* **Processes.** Under ``jax.distributed`` (many machines, or several processes on
  one), chunk ``c`` belongs to process ``c % num_processes``; each process runs its
  own chunks on its own local devices (no cross-process collectives in the hot
  path, so processes never wait on one another) and the per-episode results are
  gathered at the end with ``jax.experimental.multihost_utils.process_allgather``.
* **Resumability.** With ``out_dir``, every finished chunk is written at once
  (atomically: a temporary file renamed into place) to
  ``out_dir/chunks/chunk-NNNNNN.jsonl``; ``resume=True`` loads those chunks and runs
  only the missing ones, so a killed run loses at most the chunks in flight and the
  final per-episode results equal an uninterrupted run's.
* **Compilation cache.** :func:`enable_compilation_cache` switches on JAX's
  persistent cache, so a second run of the same job skips compilation.

Output directory layout (``out_dir``)::

    manifest.json          the run's identity (episodes, steps, chunk size, key, meta)
    chunks/chunk-*.jsonl   one line per episode, written as each chunk finishes
    episodes.jsonl         all episodes in order (written by process 0 at the end)
    summary.json           the summary dict (process 0)

Each episode line holds ``episode`` (index), ``discounted_return``, ``return``,
``steps``, ``terminated`` and ``info_sum`` (per planner-info key, the sum over the
episode's steps).
"""
from __future__ import annotations

import json
import math
import os
import re
import socket
import sys
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

__all__ = [
    "configure_host_devices", "available_cores", "use_cores", "compile_small_loops",
    "SMALL_LOOP_BYTES", "prefer_wide_vectors", "xla_cpu_defaults", "enable_compilation_cache",
    "default_cache_dir", "init_distributed", "check_coordinator", "local_mesh",
    "compile_per_device", "load_on_devices", "chunk_plan", "default_chunk_size", "run_batch",
    "BatchResult", "ProgressBar", "RunDirError", "load_episodes", "write_summary",
    "plot_returns", "clear_compiled",
]

_DEVICE_FLAG = "--xla_force_host_platform_device_count"
_EXTRA_FLAG = "--xla_backend_extra_options"
_SMALL_LOOP_KEY = "xla_cpu_small_while_loop_byte_threshold"
#: The default of :func:`compile_small_loops`: loops touching fewer bytes are
#: compiled as one function (see there for the measurements behind it).
SMALL_LOOP_BYTES = 10_000
_VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
MANIFEST_VERSION = 1


class RunDirError(ValueError):
    """The output directory cannot be used (an existing run without ``resume``,
    or a run with different settings)."""


# --------------------------------------------------------------------------- devices

def available_cores() -> int:
    """CPU cores this process may run on (respects ``taskset`` / cgroups affinity)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _backends_initialized() -> bool:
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
    bytes), and there the hand-offs cost more than the second core gives: measured
    on this project's 2-core machine, PO-UCT on Tiger at batch 1 ran 38k
    simulations/s on two cores and 80k on one, POMCP on RockSample(7,8) at batch
    1,000 ran 114k as one program over two cores and 258k as one program per core
    (BENCHMARKS.md). Programs of larger operations (PBVI's backups on TagAvoid or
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
    if _backends_initialized():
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
    if _backends_initialized():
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
    instead. Measured on this project's 2-core machine (one core, 1,000
    simulations per step; BENCHMARKS.md): PO-UCT on Tiger at batch 1 went from
    78k to 195k simulations/s, POMCP on RockSample(7,8) from 75k to 112k. Why
    10 kB: 100 kB gave the same tree-search speeds but slowed PBVI on TagAvoid by
    about 10% (loops over its larger arrays lose XLA's thread pool), and 1 MB
    slowed Tiger at batch 1,000 from 839k to 671k (vmapped loops are better left
    to the thunk runtime); at 1 kB the gain is mostly gone (72k on Tiger).

    :mod:`pomdpjax` calls this on import (set ``POMDPJAX_XLA_DEFAULTS=0`` to keep
    XLA's default). It sets ``xla_backend_extra_options`` in ``XLA_FLAGS``, read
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
    if _EXTRA_FLAG in flags or _backends_initialized():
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
    instead of its default 256.

    Why: a batched search step is a few dozen element-wise kernels over
    ``[batch, ...]`` arrays (selects, compares, gathers, Philox rounds), and LLVM's
    default on AVX-512 machines is to use half the register. Measured on this
    project's 2-core machine (BENCHMARKS.md): PO-UCT on Tiger at batch 1,000 went
    from about 1.0M to 1.2M simulations/s, POMCP on RockSample(7,8) by 5-10%;
    batch 1 and PBVI are unchanged, and a POMCP search gives the same tree bit for
    bit.

    Set only when the CPU has AVX-512, JAX's backend does not exist yet, the user
    has not set ``--xla_cpu_prefer_vector_width`` and jaxlib is 0.10 or later (an
    unknown ``XLA_FLAGS`` entry aborts the process, so older releases are left
    alone). :mod:`pomdpjax` calls it on import with :func:`compile_small_loops`
    (``POMDPJAX_XLA_DEFAULTS=0`` turns both off).

    Args:
      width: 128, 256 or 512.

    Returns:
      ``True`` when the flag was set now.
    """
    if width not in (128, 256, 512):
        raise ValueError(f"width must be 128, 256 or 512 bits, got {width!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if (_VECTOR_FLAG in flags or _backends_initialized() or not _cpu_has_avx512()
            or not _jaxlib_knows_vector_flag()):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_VECTOR_FLAG}={int(width)}".strip()
    return True


def xla_cpu_defaults() -> None:
    """What ``import pomdpjax`` does unless ``POMDPJAX_XLA_DEFAULTS=0``:
    :func:`compile_small_loops` and :func:`prefer_wide_vectors`."""
    compile_small_loops()
    prefer_wide_vectors()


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
    :func:`default_cache_dir`); every compiled program is cached, however quick its
    compilation, so a second run of the same job loads it instead of compiling."""
    import jax

    p = Path(path) if path is not None else default_cache_dir()
    p.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(p))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return p


# --------------------------------------------------------------------------- processes

def _split_address(address: str) -> tuple[str, int]:
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator must be HOST:PORT with a port in 1..65535, got {address!r}")
    return host.strip("[]"), int(port)


def check_coordinator(address: str, process_id: int, timeout_s: float) -> None:
    """Fail fast, with a clear ``ConnectionError``, where ``jax.distributed`` would
    abort the process: process 0 must be able to bind the port; the others must
    reach the coordinator within ``timeout_s`` seconds (retried every 0.2 s)."""
    host, port = _split_address(address)
    if process_id == 0:
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind(("", port))
        except OSError as e:
            raise ConnectionError(f"coordinator port {port} cannot be bound on this machine "
                                  f"(process 0 runs the coordinator): {e.strerror or e}")
        return
    deadline = time.monotonic() + float(timeout_s)
    last = None
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return
        except OSError as e:
            last = e
        if time.monotonic() >= deadline:
            raise ConnectionError(f"coordinator {address} unreachable after {timeout_s:g} s "
                                  f"({getattr(last, 'strerror', None) or last}); start process 0 "
                                  f"first or check --coordinator")
        time.sleep(0.2)


def init_distributed(address: str, num_processes: int, process_id: int,
                     timeout_s: float = 60.0) -> None:
    """``jax.distributed.initialize`` after :func:`check_coordinator`.

    Must run before any JAX computation. ``timeout_s`` bounds how long the
    processes wait for one another to connect.
    """
    if int(num_processes) <= 0:
        raise ValueError(f"num_processes must be a positive integer, got {num_processes}")
    if not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"process_id must be in [0, {num_processes}), got {process_id}")
    check_coordinator(address, int(process_id), timeout_s)
    import jax

    jax.distributed.initialize(coordinator_address=address, num_processes=int(num_processes),
                               process_id=int(process_id),
                               initialization_timeout=max(1, int(math.ceil(timeout_s))))


# --------------------------------------------------------------------------- runner

def local_mesh(devices: Sequence[Any] | int | None = None):
    """A 1-D mesh (axis ``"episodes"``) over this process's devices.

    Args:
      devices: a device list, a count (the first ``n`` local devices), or ``None``
        for all local devices.
    """
    import jax
    from jax.sharding import Mesh

    local = jax.local_devices()
    if devices is None:
        devs = local
    elif isinstance(devices, int):
        if not 0 < devices <= len(local):
            raise ValueError(f"devices must be in [1, {len(local)}] (local devices), got {devices}")
        devs = local[:devices]
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("devices must not be empty")
    return Mesh(np.asarray(devs), ("episodes",))


def compile_per_device(env_model, agent_model, belief0, planner, max_steps, mesh,
                       keys: Any) -> list:
    """One compiled single-device runner per device of ``mesh``.

    ``keys`` is a key array laid out over ``mesh`` (``NamedSharding``, axis
    ``"episodes"``); each device's program takes its own ``B / D`` keys.

    Why per-device programs rather than one ``shard_map`` (or GSPMD, or ``pmap``)
    program: with jax 0.10.2 on CPU, XLA cannot lower the Philox PRNG's ``mulhi``
    under any sharding annotation ("Unable to convert MHLO to StableHLO"), and the
    tree-search planners draw from Philox keys. Separate programs, dispatched
    asynchronously, keep every device busy, give each its own early exit, and
    compute exactly the same per-episode function.

    The programs are the same but for their device, so only the first device's
    is compiled; the others load its machine code (:func:`load_on_devices`).
    """
    from pomdpjax.simulate import make_batch_runner

    import inspect

    placed = "devices" in inspect.signature(make_batch_runner).parameters
    shards = sorted(keys.addressable_shards, key=lambda sh: sh.index[0].start or 0)

    def lower(sh):
        extra = {"devices": [sh.device]} if placed else {}
        runner = make_batch_runner(env_model, agent_model, belief0, planner, max_steps, **extra)
        return runner.lower(sh.data)

    return load_on_devices(lower, shards[0], shards[1:])


def load_on_devices(lower: Callable[[Any], Any], first: Any, others: Sequence[Any],
                    fallback: bool = True) -> list:
    """Compile ``lower(first)`` once and load its executable on ``others``' devices.

    Args:
      lower: ``item -> jax.stages.Lowered``, a single-device program placed on
        ``item.device`` (the programs of all items must differ in their device
        alone: same function, same shapes).
      first, others: items with a ``.device`` (array shards, say).
      fallback: when loading a copy fails, compile each other item's program
        instead (``False``: raise; the benchmarks and tests use it to be sure
        that the copies were loaded).

    Returns:
      ``[compiled for first] + [one per item of others]``, each taking arguments
      on its own item's device.

    Why: XLA:CPU compiles a program's kernels on a thread pool over every core,
    so one compilation on a 2-core machine takes about half the wall time of two
    compiled side by side, one core each (measured: POMCP on RockSample(7,8), a
    ``vmap`` over 500 beliefs, 7.7 s against 14-17 s; BENCHMARKS.md). The machine
    code of a single-device program does not depend on which device it runs on, so
    the other devices load a copy of it with their own device assignment
    (``client.deserialize_executable``: 0.6 s for that program). Where that is not possible
    (a JAX without the private serialisation API, a program with closed-over
    constants), each device's program is compiled, in parallel threads, as
    before.

    With the persistent compilation cache on (:func:`enable_compilation_cache`),
    every device's program is compiled, or loaded from the cache, for its own
    device, as before, so that every one of them lands in the cache. Copies would
    leave the cache without the other devices' programs, and cannot be made from
    a program that was itself loaded from the cache (jaxlib 0.10.2: the copy
    loads, then fails at its first call with "Function ... not found"); so a
    second run would compile them all over again (measured on the main job:
    38 s of compilation in the second run, against 10 s with every program
    cached).
    """
    if others and _persistent_cache_on():
        if not fallback:
            raise RuntimeError("the persistent compilation cache is on: every device's program "
                               "is compiled (or loaded from the cache) for its own device")
        return _compile_each(lower, [first, *others])
    compiled0 = lower(first).compile()
    try:
        return [compiled0] + [_load_copy(compiled0, item.device) for item in others]
    except Exception:  # noqa: BLE001 - private API moved or refused: compile them
        if not fallback:
            raise
    return [compiled0] + _compile_each(lower, others)


def _compile_each(lower: Callable[[Any], Any], items: Sequence[Any]) -> list:
    """Each item's own program: lowered in turn, compiled in parallel threads."""
    from concurrent.futures import ThreadPoolExecutor

    lowered = [lower(item) for item in items]
    if len(lowered) == 1:
        return [lowered[0].compile()]
    with ThreadPoolExecutor(max_workers=len(lowered)) as pool:
        return list(pool.map(lambda lo: lo.compile(), lowered))


def _persistent_cache_on() -> bool:
    """Whether JAX's persistent compilation cache is switched on (a directory set)."""
    import jax

    return bool(jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir)


def _load_copy(compiled: Any, device: Any) -> Any:
    """``compiled`` (a single-device ``jax.stages.Compiled``) loaded on ``device``.

    Goes through ``jax.experimental.serialize_executable`` with the device
    assignment replaced; raises if any part of that path is missing.
    """
    import io

    import jax
    from jax._src.lib import xla_client as xc
    from jax.experimental import serialize_executable as se

    payload, in_tree, out_tree = se.serialize(compiled)
    options = xc.CompileOptions()
    options.device_assignment = xc.DeviceAssignment.create(np.array([[device.id]]))

    class _Unpickler(se._JaxPjrtUnpickler):
        def persistent_load(self, pid):
            if pid[0] == "device":
                return device
            if pid[0] == "exec":
                return self.backend.deserialize_executable(
                    pid[1], executable_devices=self.execution_devices,
                    compile_options=options)
            return super().persistent_load(pid)

    unloaded, args_info_flat, no_kwargs = _Unpickler(io.BytesIO(payload), device.client,
                                                     [device]).load()
    return jax.stages.Compiled(unloaded.load(), [], in_tree.unflatten(args_info_flat),
                               out_tree, no_kwargs=no_kwargs)


def _run_per_device(compiled: list, keys: Any) -> Any:
    """Dispatch every device's program (asynchronously), then gather to numpy in
    episode order."""
    import jax

    shards = sorted(keys.addressable_shards, key=lambda sh: sh.index[0].start or 0)
    outs = [c(sh.data) for c, sh in zip(compiled, shards)]
    outs = [jax.tree_util.tree_map(np.asarray, o) for o in outs]
    if len(outs) == 1:
        return outs[0]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *outs)


_COMPILED: "OrderedDict[tuple, tuple]" = OrderedDict()
_COMPILED_MAX = 8


def _compiled_runner(env_model, agent_model, belief0, planner, max_steps, mesh, keys):
    """The per-device compiled runners for this problem and batch, from a small
    in-process cache (the last :data:`_COMPILED_MAX` problems).

    The cache key is the identity of the models, belief and planner (the entry
    holds them, so an identity cannot be reused while it is cached), the step cap,
    the devices and the key batch's shape and dtype: calling :func:`run_batch`
    again on the same problem (resuming, a notebook's second run) compiles nothing.
    """
    ck = (id(env_model), id(agent_model), id(belief0), id(planner), int(max_steps),
          tuple(d.id for d in mesh.devices.flat), tuple(keys.shape), str(keys.dtype))
    hit = _COMPILED.get(ck)
    if hit is not None:
        _COMPILED.move_to_end(ck)
        return hit[1]
    compiled = compile_per_device(env_model, agent_model, belief0, planner, max_steps, mesh, keys)
    _COMPILED[ck] = ((env_model, agent_model, belief0, planner), compiled)
    while len(_COMPILED) > _COMPILED_MAX:
        _COMPILED.popitem(last=False)
    return compiled


def clear_compiled() -> None:
    """Empty the in-process cache of compiled runners."""
    _COMPILED.clear()


def default_chunk_size(num_episodes: int, num_workers: int = 1) -> int:
    """Episodes per chunk: about 20 chunks per run (for progress and resumability)
    of a target between 64 and 1024 episodes, balanced so that the last chunk is not
    mostly padding (200 episodes: 4 chunks of 50, not 64 + 64 + 64 + 8), rounded up
    to a multiple of ``num_workers`` (the devices) and never more than the run."""
    n, w = int(num_episodes), max(1, int(num_workers))
    target = max(64, min(1024, math.ceil(n / 20)), w)
    chunks = math.ceil(n / target)
    c = math.ceil(n / chunks)
    c = math.ceil(c / w) * w
    return min(n, c)


def chunk_plan(num_episodes: int, chunk_size: int, process_id: int = 0,
               num_processes: int = 1) -> list[tuple[int, int, int]]:
    """``(chunk index, first episode, count)`` of this process's chunks: chunk ``c``
    covers episodes ``[c·chunk_size, min(N, (c+1)·chunk_size))`` and belongs to
    process ``c % num_processes``."""
    n, c = int(num_episodes), int(chunk_size)
    if n <= 0 or c <= 0:
        raise ValueError(f"num_episodes and chunk_size must be positive, got {n}, {c}")
    return [(i, s, min(c, n - s)) for i, s in enumerate(range(0, n, c))
            if i % int(num_processes) == int(process_id)]


# --------------------------------------------------------------------------- records

class BatchResult(NamedTuple):
    """Per-episode results in episode order (numpy, length N) and the summary.

    Attributes:
      index: int64[N] episode indices ``0..N-1``.
      discounted_returns: float32[N]; returns: float32[N] (undiscounted);
      steps: int32[N]; terminated: bool[N];
      info_sums: dict name -> float32[N], the sum of a scalar planner-info entry over
        the episode's steps (zero on steps after termination).
      computed: bool[N], the episode was computed by this call (not loaded by
        ``resume``).
      summary: dict, see :func:`run_batch`.
    """

    index: np.ndarray
    discounted_returns: np.ndarray
    returns: np.ndarray
    steps: np.ndarray
    terminated: np.ndarray
    info_sums: dict
    computed: np.ndarray
    summary: dict


def _records(start: int, ep: Any, count: int) -> list[dict]:
    info = {k: np.asarray(v)[:count].sum(axis=1) for k, v in ep.info.items()}
    disc = np.asarray(ep.discounted_return)[:count]
    ret = np.asarray(ep.undiscounted_return)[:count]
    steps = np.asarray(ep.steps)[:count]
    term = np.asarray(ep.terminated)[:count]
    return [{"episode": start + j, "discounted_return": float(disc[j]), "return": float(ret[j]),
             "steps": int(steps[j]), "terminated": bool(term[j]),
             "info_sum": {k: float(v[j]) for k, v in info.items()}} for j in range(count)]


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file and rename it into place: a killed process
    leaves either the whole file or none. (No ``fsync``: this guards against the
    process dying, not the machine; it cost milliseconds per chunk.)"""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _chunk_path(out_dir: Path, c: int) -> Path:
    return out_dir / "chunks" / f"chunk-{c:06d}.jsonl"


def _read_chunk(path: Path, start: int, count: int) -> list[dict] | None:
    try:
        lines = path.read_text().splitlines()
        recs = [json.loads(x) for x in lines if x.strip()]
    except (OSError, ValueError):
        return None
    if len(recs) != count or [r.get("episode") for r in recs] != list(range(start, start + count)):
        return None
    return recs


def load_episodes(path: str | os.PathLike) -> list[dict]:
    """Read ``episodes.jsonl`` (or a chunk file) back into a list of dicts."""
    return [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]


def _check_manifest(out_dir: Path, manifest: dict, resume: bool) -> None:
    path = out_dir / "manifest.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError as e:
            raise RunDirError(f"{path} is not valid JSON ({e})")
        if not resume:
            raise RunDirError(f"{out_dir} already holds a run; pass --resume to continue it "
                              f"or choose another --out directory")
        for k in sorted(set(old) | set(manifest)):
            if old.get(k) != manifest.get(k):
                raise RunDirError(f"cannot resume {out_dir}: {k} was {old.get(k)!r}, "
                                  f"now {manifest.get(k)!r}")


# --------------------------------------------------------------------------- progress

class ProgressBar:
    """A one-line progress bar on ``stream`` (stderr): episodes done, episodes per
    second over this run's computed chunks, and the time left.

    On a terminal the line is redrawn in place; elsewhere (logs, pipes) a line is
    printed at each tenth of the run.
    """

    def __init__(self, total: int, stream=None, enabled: bool = True, label: str = ""):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.label = label
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0: float | None = None
        self._base = 0
        self._last_decile = -1

    def start(self, done: int = 0) -> None:
        self._t0 = time.perf_counter()
        self._base = int(done)
        self.update(done)

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        if self._t0 is None:
            self.start(done)
            return
        dt = time.perf_counter() - self._t0
        new = done - self._base
        rate = new / dt if dt > 0 and new > 0 else float("nan")
        left = (self.total - done) / rate if rate == rate and rate > 0 else float("nan")
        frac = done / self.total if self.total else 1.0
        width = 24
        fill = int(round(frac * width))
        bar = "#" * fill + "-" * (width - fill)
        eta = _fmt_time(left) if left == left else "?"
        rs = f"{rate:,.1f}" if rate == rate else "?"
        line = (f"{self.label}[{bar}] {done}/{self.total} episodes  {rs} ep/s  "
                f"{_fmt_time(dt)} elapsed  {eta} left")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done >= self.total else ""))
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= self.total:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()


def _fmt_time(s: float) -> str:
    s = max(0.0, float(s))
    m, sec = divmod(int(round(s)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


# --------------------------------------------------------------------------- main entry

def _gather(local: dict, scalars: dict, plan_len: int) -> tuple[dict, list[dict]]:
    """All processes' per-episode arrays (each padded to ``plan_len``) and timing
    scalars, gathered with ``process_allgather``."""
    import jax
    from jax.experimental import multihost_utils

    keys = sorted(local)
    pad = {}
    for k in keys:
        v = np.asarray(local[k])
        p = np.full((plan_len,) + v.shape[1:], -1 if k == "index" else 0, dtype=v.dtype)
        p[: v.shape[0]] = v
        pad[k] = p
    sc = np.asarray([scalars[k] for k in sorted(scalars)], np.float32)
    got = multihost_utils.process_allgather((pad, sc))
    arrays, sc_all = jax.tree_util.tree_map(np.asarray, got)
    merged = {}
    idx = arrays["index"].reshape(-1)
    keep = idx >= 0
    for k in keys:
        a = arrays[k]
        merged[k] = a.reshape((a.shape[0] * a.shape[1],) + a.shape[2:])[keep]
    per_proc = [dict(zip(sorted(scalars), map(float, row))) for row in sc_all]
    return merged, per_proc


def run_batch(
    key: Any,
    env_model: Any,
    agent_model: Any,
    belief0: Any,
    planner: Any,
    num_episodes: int,
    max_steps: int,
    *,
    chunk_size: int | None = None,
    devices: Sequence[Any] | int | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    meta: dict | None = None,
    progress: Callable[[int, int], None] | bool | None = None,
    on_chunk: Callable[[int, int, int], None] | None = None,
) -> BatchResult:
    """Evaluate ``planner`` over ``num_episodes`` seeds: chunked, sharded over the
    local devices, split over ``jax.distributed`` processes, resumable from
    ``out_dir``.

    Args:
      key: base PRNG key; episode ``i`` uses ``fold_in(key, i)`` (as
        :func:`pomdpjax.simulate.evaluate`), so results do not depend on chunk size,
        device count or process count.
      env_model, agent_model, belief0, planner, max_steps: as in
        :func:`pomdpjax.simulate.run_episode`.
      num_episodes: > 0.
      chunk_size: episodes per chunk (default :func:`default_chunk_size`). A chunk
        is padded up to a multiple of the device count; it is the unit written to
        disk and resumed.
      devices: local devices to shard over (list, count, or ``None`` for all).
      out_dir: where chunks, ``episodes.jsonl`` and ``summary.json`` go (see the
        module docstring). Under several processes they may share it (a shared file
        system) or each use its own; the gathered results are written by process 0.
      resume: continue the run already in ``out_dir`` (its settings must match).
      meta: JSON-able description of the run (environment, solver, settings) kept
        in the manifest and checked on resume.
      progress: ``True`` for a :class:`ProgressBar` on stderr, or a callback
        ``(episodes done, total)`` called after compilation and after each chunk
        (this process's share).
      on_chunk: callback ``(chunk index, first episode, count)`` after a chunk is
        computed and written.

    Returns:
      :class:`BatchResult` (all processes' episodes, on every process). ``summary``
      holds :func:`pomdpjax.simulate.summarize`'s keys and ``compile_s``, ``run_s``
      (the slowest process), ``env_steps_per_s`` (steps computed in this call / run
      time), ``plan_s_per_step`` (run time / steps computed: amortised wall time per
      environment step, planning included, all devices working in parallel),
      ``mean_<k>`` (a planner-info entry averaged over steps taken), ``sims_per_s``
      and ``total_sims`` when the info has ``num_sims``, ``tree_full_steps`` when it
      has ``tree_full``, and ``devices``, ``processes``, ``chunk_size``,
      ``computed_episodes``, ``resumed_episodes``.

    Raises:
      ValueError: non-positive counts; :class:`RunDirError` for an unusable
        ``out_dir``.
    """
    import jax

    from pomdpjax.models.base import check_key
    from pomdpjax.simulate import episode_keys, summarize

    n = int(num_episodes)
    if n <= 0:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes}")
    if int(max_steps) <= 0:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    check_key(key)
    mesh = local_mesh(devices)
    ndev = int(mesh.size)
    pid, nproc = jax.process_index(), jax.process_count()
    chunk = int(chunk_size) if chunk_size is not None else default_chunk_size(n, ndev)
    if chunk <= 0:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size}")
    chunk = min(chunk, n)
    batch = math.ceil(chunk / ndev) * ndev
    plan = chunk_plan(n, chunk, pid, nproc)
    plan_len = sum(c for _, _, c in plan)
    max_plan_len = max(sum(c for _, _, c in chunk_plan(n, chunk, p, nproc)) for p in range(nproc))

    out = Path(out_dir) if out_dir is not None else None
    key_data = np.asarray(jax.random.key_data(key)).tolist() \
        if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else np.asarray(key).tolist()
    if out is not None:
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        manifest = {"version": MANIFEST_VERSION, "num_episodes": n, "max_steps": int(max_steps),
                    "chunk_size": chunk, "key_data": key_data, "meta": meta or {}}
        manifest = json.loads(json.dumps(manifest))
        # Every process checks before any writes (the same decision everywhere on a
        # shared directory), then each writes the same manifest (harmless races).
        _check_manifest(out, manifest, resume)
        if nproc > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("pomdpjax.batch.manifest")
        _write_atomic(out / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True) + "\n")

    bar = None
    if progress is True:
        bar = ProgressBar(plan_len, label=f"[process {pid}] " if nproc > 1 else "")
        report = bar.update
    elif callable(progress):
        report = lambda d: progress(d, plan_len)  # noqa: E731
    else:
        report = None

    recs: dict[int, list[dict]] = {}
    if out is not None and resume:
        for c, s, cnt in plan:
            r = _read_chunk(_chunk_path(out, c), s, cnt)
            if r is not None:
                recs[c] = r
    resumed = sum(len(r) for r in recs.values())
    todo = [(c, s, cnt) for c, s, cnt in plan if c not in recs]

    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("episodes"))
    compile_s = 0.0
    run_s = 0.0
    computed_steps = 0
    computed_sims = 0.0
    computed_ids: set[int] = set()
    if todo:
        t0 = time.perf_counter()
        keys0 = jax.device_put(episode_keys(key, todo[0][1], batch), sharding)
        compiled = _compiled_runner(env_model, agent_model, belief0, planner, int(max_steps),
                                    mesh, keys0)
        compile_s = time.perf_counter() - t0
        done = resumed
        if bar is not None:
            bar.start(done)
        elif report is not None:
            report(done)
        t0 = time.perf_counter()
        for c, s, cnt in todo:
            keys = jax.device_put(episode_keys(key, s, batch), sharding)
            ep = _run_per_device(compiled, keys)
            r = _records(s, ep, cnt)
            if out is not None:
                _write_atomic(_chunk_path(out, c), "".join(json.dumps(x) + "\n" for x in r))
            recs[c] = r
            computed_ids.update(range(s, s + cnt))
            computed_steps += int(np.asarray(ep.steps)[:cnt].sum())
            if "num_sims" in ep.info:
                computed_sims += float(np.asarray(ep.info["num_sims"])[:cnt].sum())
            done += cnt
            if on_chunk is not None:
                on_chunk(c, s, cnt)
            if report is not None:
                report(done)
        run_s = time.perf_counter() - t0
    elif report is not None:
        report(resumed)

    flat = [x for c in sorted(recs) for x in recs[c]]
    info_keys = sorted({k for x in flat for k in x["info_sum"]})
    local = {
        "index": np.asarray([x["episode"] for x in flat], np.int32),
        "disc": np.asarray([x["discounted_return"] for x in flat], np.float32),
        "ret": np.asarray([x["return"] for x in flat], np.float32),
        "steps": np.asarray([x["steps"] for x in flat], np.int32),
        "term": np.asarray([x["terminated"] for x in flat], bool),
        "computed": np.asarray([x["episode"] in computed_ids for x in flat], bool),
        "info": np.asarray([[x["info_sum"].get(k, 0.0) for k in info_keys] for x in flat],
                           np.float32).reshape(len(flat), len(info_keys)),
    }
    scalars = {"compile_s": compile_s, "run_s": run_s, "steps": float(computed_steps),
               "sims": computed_sims, "devices": float(ndev)}
    if nproc > 1:
        local, per_proc = _gather(local, scalars, max_plan_len)
    else:
        per_proc = [scalars]
    order = np.argsort(local["index"], kind="stable")
    local = {k: v[order] for k, v in local.items()}
    if local["index"].shape[0] != n or not np.array_equal(local["index"], np.arange(n)):
        raise RuntimeError(f"gathered {local['index'].shape[0]} episodes, expected {n} "
                           f"(indices 0..{n - 1})")

    summary = summarize(local["disc"], local["ret"], local["steps"])
    run_max = max(p["run_s"] for p in per_proc)
    steps_done = sum(p["steps"] for p in per_proc)
    sims_done = sum(p["sims"] for p in per_proc)
    summary.update(
        compile_s=max(p["compile_s"] for p in per_proc),
        run_s=run_max,
        env_steps_per_s=steps_done / run_max if run_max > 0 else float("nan"),
        plan_s_per_step=run_max / steps_done if steps_done > 0 else float("nan"),
        devices=int(sum(p["devices"] for p in per_proc)), processes=nproc, chunk_size=chunk,
        computed_episodes=int(local["computed"].sum()),
        resumed_episodes=n - int(local["computed"].sum()),
    )
    total_steps = max(summary["total_steps"], 1)
    info_sums = {k: local["info"][:, i] for i, k in enumerate(info_keys)}
    for k, v in info_sums.items():
        summary[f"mean_{k}"] = float(v.astype(np.float64).sum() / total_steps)
    if "num_sims" in info_sums:
        summary["total_sims"] = float(info_sums["num_sims"].astype(np.float64).sum())
        summary["sims_per_s"] = sims_done / run_max if run_max > 0 else float("nan")
    if "tree_full" in info_sums:
        summary["tree_full_steps"] = int(np.rint(info_sums["tree_full"].astype(np.float64).sum()))

    result = BatchResult(local["index"].astype(np.int64), local["disc"], local["ret"],
                         local["steps"], local["term"], info_sums, local["computed"], summary)
    if out is not None and pid == 0:
        lines = []
        for j in range(n):
            lines.append(json.dumps({
                "episode": j, "discounted_return": float(result.discounted_returns[j]),
                "return": float(result.returns[j]), "steps": int(result.steps[j]),
                "terminated": bool(result.terminated[j]),
                "info_sum": {k: float(v[j]) for k, v in info_sums.items()}}) + "\n")
        _write_atomic(out / "episodes.jsonl", "".join(lines))
    return result


def write_summary(out_dir: str | os.PathLike, summary: dict) -> Path:
    """Write ``summary.json`` in ``out_dir`` (atomically) and return its path."""
    p = Path(out_dir) / "summary.json"
    _write_atomic(p, json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return p


def plot_returns(path: str | os.PathLike, discounted_returns: np.ndarray, title: str = "") -> Path:
    """Save a figure: the distribution of discounted returns (histogram) and the
    running mean with its 95% interval (normal approximation, s.e. with ddof=1).

    Raises:
      ImportError: matplotlib is missing (``pip install 'pomdpjax[plot]'``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(discounted_returns, np.float64)
    k = np.arange(1, x.size + 1)
    mean = np.cumsum(x) / k
    sq = np.cumsum(x * x)
    var = np.where(k > 1, (sq - k * mean * mean) / np.maximum(k - 1, 1), np.nan)
    se = np.sqrt(np.maximum(var, 0.0) / k)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.hist(x, bins=min(50, max(5, int(np.sqrt(x.size)))), color="tab:blue", alpha=0.8)
    a1.axvline(mean[-1], color="k", lw=1, label=f"mean {mean[-1]:.3f}")
    a1.set_xlabel("discounted return")
    a1.set_ylabel("episodes")
    a1.legend()
    a2.plot(k, mean, color="tab:blue", lw=1, label="running mean")
    a2.fill_between(k, mean - 1.96 * se, mean + 1.96 * se, color="tab:blue", alpha=0.25,
                    label="95% interval")
    a2.set_xlabel("episodes")
    a2.set_ylabel("mean discounted return")
    a2.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
