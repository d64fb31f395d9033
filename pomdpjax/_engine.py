"""The evaluation engine shared by :func:`pomdpjax.simulate.evaluate` and the main
job (:func:`pomdpjax.batch.run_batch`): one chunker, one multi-device strategy,
one result type.

* **Chunks.** Episodes ``0..N-1`` are cut into chunks of ``chunk_size``
  (:func:`chunk_plan`); every chunk is run as one compiled batch of
  :func:`padded_batch` keys (the last chunk padded), so one compilation serves
  every chunk. Episode ``i`` always uses ``fold_in(key, i)``: results do not
  depend on the chunk size, the device count or the process count.
* **Devices.** A chunk's keys are laid out over the devices of a 1-D mesh
  (:func:`local_mesh`, axis ``"episodes"``) and each device runs its own
  compiled single-device program on its slice (:func:`compile_per_device`,
  dispatched asynchronously; see there for why not one ``shard_map`` program).
  On a CPU there is one device per core once
  :func:`pomdpjax.runtime.configure_host_devices` has run.
* **Result.** :class:`EvalResult`, per-episode numpy arrays in episode order
  and a summary dict (:func:`pomdpjax._report.run_summary`).

:func:`compile_chunks` and :func:`run_chunk` are the two calls both entry points
make; ``run_batch`` adds files, resume, progress and processes around them.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from pomdpjax._episode import episode_keys, make_batch_runner
from pomdpjax.runtime import compilation_cache_on

__all__ = ["EvalResult", "local_mesh", "compile_per_device", "load_on_devices",
           "run_per_device", "clear_compiled", "default_chunk_size", "eval_chunk_size",
           "padded_batch", "chunk_plan", "compile_chunks", "run_chunk", "concat_episodes"]


class EvalResult(NamedTuple):
    """Per-episode results in episode order (numpy, length N) and a summary dict.

    The result of both :func:`pomdpjax.simulate.evaluate` and
    :func:`pomdpjax.batch.run_batch` (``BatchResult`` is this type).

    Attributes:
      discounted_returns: float32[N]; returns: float32[N] (undiscounted);
      steps: int32[N], steps taken;
      info: dict name -> float32[N, T], a scalar planner-info entry per step
        (zero after termination); ``evaluate`` fills it, ``run_batch`` keeps
        only the sums (``{}``);
      summary: dict (see :func:`pomdpjax._report.run_summary`);
      terminated: bool[N], a terminal state was reached;
      invalid_actions: int32[N], steps whose planner action was out of range;
      info_sums: dict name -> float32[N], an info entry summed over the episode;
      index: int64[N], the episode indices ``0..N-1``;
      computed: bool[N], computed by this call (``False``: loaded by ``resume``).
    """

    discounted_returns: np.ndarray
    returns: np.ndarray
    steps: np.ndarray
    info: dict
    summary: dict
    terminated: np.ndarray | None = None
    invalid_actions: np.ndarray | None = None
    info_sums: dict | None = None
    index: np.ndarray | None = None
    computed: np.ndarray | None = None


# --------------------------------------------------------------------------- devices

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
    shards = sorted(keys.addressable_shards, key=lambda sh: sh.index[0].start or 0)

    def lower(sh):
        runner = make_batch_runner(env_model, agent_model, belief0, planner, max_steps,
                                   devices=[sh.device])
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
    compiled side by side, one core each (BENCHMARKS.md). The machine code of a
    single-device program does not depend on which device it runs on, so the
    other devices load a copy of it with their own device assignment
    (``client.deserialize_executable``, a fraction of a compilation). Where that is not possible
    (a JAX without the private serialisation API, a program with closed-over
    constants), each device's program is compiled, in parallel threads, as
    before.

    With the persistent compilation cache on (:func:`pomdpjax.runtime.enable_compilation_cache`),
    every device's program is compiled, or loaded from the cache, for its own
    device, as before, so that every one of them lands in the cache. Copies would
    leave the cache without the other devices' programs, and cannot be made from
    a program that was itself loaded from the cache (jaxlib 0.10.2: the copy
    loads, then fails at its first call with "Function ... not found"); so a
    second run would compile them all over again.
    """
    if others and compilation_cache_on():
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


def run_per_device(compiled: list, keys: Any) -> Any:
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


def eval_chunk_size(num_episodes: int, chunk_size: int | None, num_devices: int,
                    max_chunk: int = 0) -> int:
    """Episodes per compiled batch of :func:`pomdpjax.simulate.evaluate`:
    ``chunk_size``, or balanced chunks of at most ``max_chunk`` (10 000 seeds
    under a cap of 8 192: two chunks of 5 000 rather than 8 192 and a padded
    8 192), rounded up to a multiple of the device count."""
    n = int(num_episodes)
    if chunk_size is None:
        chunks = -(-n // max_chunk)
        chunk = -(-n // chunks)
    else:
        chunk = int(chunk_size)
        if chunk <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    return -(-chunk // num_devices) * num_devices


def padded_batch(chunk_size: int, num_devices: int) -> int:
    """The compiled batch of a chunk: ``chunk_size`` rounded up to a multiple of
    the device count (every device takes an equal share; the padding's episodes
    are computed and dropped)."""
    return math.ceil(int(chunk_size) / int(num_devices)) * int(num_devices)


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


# --------------------------------------------------------------------------- the chunk loop

def compile_chunks(key: Any, env_model, agent_model, belief0, planner, max_steps: int, mesh,
                   batch: int, *, cached: bool) -> tuple[list, Any, float]:
    """The per-device programs for batches of ``batch`` keys over ``mesh``.

    Args:
      key: the run's base key (its shape and implementation fix the programs).
      cached: take them from (and keep them in) the in-process cache of the last
        few problems (:func:`clear_compiled`), keyed by the identity of the
        models, belief and planner.

    Returns:
      ``(programs, sharding, compile_s)``: what :func:`run_chunk` takes, and the
      wall time spent compiling (or loading) them.
    """
    import jax

    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("episodes"))
    t0 = time.perf_counter()
    keys = jax.device_put(episode_keys(key, 0, batch), sharding)
    if cached:
        compiled = _compiled_runner(env_model, agent_model, belief0, planner, max_steps, mesh, keys)
    else:
        compiled = compile_per_device(env_model, agent_model, belief0, planner, max_steps, mesh,
                                      keys)
    return compiled, sharding, time.perf_counter() - t0


def run_chunk(compiled: list, sharding: Any, key: Any, start: int, batch: int, count: int) -> Any:
    """Episodes ``start .. start+count-1`` (``count <= batch``): an
    :class:`pomdpjax.simulate.Episode` of numpy arrays, leading axis ``count``."""
    import jax

    keys = jax.device_put(episode_keys(key, start, batch), sharding)
    ep = run_per_device(compiled, keys)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:count], ep)


def concat_episodes(parts: Sequence[Any]) -> Any:
    """Chunks' :class:`~pomdpjax.simulate.Episode` batches joined along the episode axis."""
    import jax

    if len(parts) == 1:
        return parts[0]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *parts)
