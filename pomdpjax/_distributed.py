"""Several processes on one job (``jax.distributed``): set-up and the gathering
of their results.

Under ``jax.distributed`` (many machines, or several processes on one) the main
job gives chunk ``c`` to process ``c % num_processes``
(:func:`pomdpjax._engine.chunk_plan`); each process runs its own chunks on its
own local devices, with no collective in the hot path, and :func:`gather`
collects the per-episode results at the end with
``jax.experimental.multihost_utils.process_allgather``.
"""
from __future__ import annotations

import math
import socket
import time

import numpy as np

__all__ = ["split_address", "check_coordinator", "init_distributed", "gather", "barrier"]


def split_address(address: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT`` (an IPv6 host may be bracketed).

    Raises:
      ValueError: not ``HOST:PORT`` with a port in 1..65535.
    """
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator must be HOST:PORT with a port in 1..65535, got {address!r}")
    return host.strip("[]"), int(port)


def check_coordinator(address: str, process_id: int, timeout_s: float) -> None:
    """Fail fast, with a clear ``ConnectionError``, where ``jax.distributed`` would
    abort the process: process 0 must be able to bind the port; the others must
    reach the coordinator within ``timeout_s`` seconds (retried every 0.2 s)."""
    host, port = split_address(address)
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


def gather(local: dict, scalars: dict, plan_len: int) -> tuple[dict, list[dict]]:
    """All processes' per-episode arrays and scalars, gathered on every process.

    Args:
      local: name -> numpy array with a leading episode axis (this process's
        episodes); ``local["index"]`` holds their episode indices (>= 0).
      scalars: name -> float (timings, counts) of this process.
      plan_len: the longest process's episode count: every array is padded to it
        (index -1 marks padding) so that ``process_allgather`` sees equal shapes.

    Returns:
      ``(merged, per_process)``: the arrays of every process, concatenated (in
      process order, padding dropped), and one scalar dict per process.
    """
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


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier ``name`` (no-op on one process)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
