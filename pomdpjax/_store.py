"""The main job's files: the manifest, chunk files written as chunks finish, and
their reading back on resume.

Output directory layout (``out_dir``)::

    manifest.json          the run's identity (episodes, steps, chunk size, key, meta)
    chunks/chunk-*.jsonl   one line per episode, written as each chunk finishes
    episodes.jsonl         all episodes in order (written by process 0 at the end)
    summary.json           the summary dict (process 0)

Each episode line holds ``episode`` (index), ``discounted_return``, ``return``,
``steps``, ``terminated``, ``invalid_actions`` and ``info_sum`` (per planner-info
key, the sum over the episode's steps). Every file is written atomically (a
temporary file renamed into place), so a killed run leaves whole chunks or none,
and resuming reruns only the chunks whose file is missing or incomplete.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RunDirError", "MANIFEST_VERSION", "make_manifest", "open_run_dir", "records",
           "write_chunk", "read_chunks", "write_episodes", "load_episodes", "write_summary",
           "write_atomic"]

MANIFEST_VERSION = 1


class RunDirError(ValueError):
    """The output directory cannot be used (an existing run without ``resume``,
    or a run with different settings)."""


def make_manifest(num_episodes: int, max_steps: int, chunk_size: int, key: Any,
                  meta: dict | None) -> dict:
    """The run's identity, as JSON data: what must match for a run to be resumed."""
    import jax

    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key_data = np.asarray(jax.random.key_data(key)).tolist()
    else:
        key_data = np.asarray(key).tolist()
    manifest = {"version": MANIFEST_VERSION, "num_episodes": int(num_episodes),
                "max_steps": int(max_steps), "chunk_size": int(chunk_size),
                "key_data": key_data, "meta": meta or {}}
    return json.loads(json.dumps(manifest))


def open_run_dir(out_dir: str | os.PathLike, manifest: dict, resume: bool) -> Path:
    """Create ``out_dir/chunks``, check ``manifest`` against the run already there
    and write it.

    Every process checks before any writes (the same decision everywhere on a
    shared directory), waits for the others, then writes the same manifest
    (harmless races).

    Raises:
      RunDirError: a run is there and ``resume`` is false, or its manifest differs.
    """
    from pomdpjax._distributed import barrier

    out = Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    _check_manifest(out, manifest, resume)
    barrier("pomdpjax.batch.manifest")
    write_atomic(out / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return out


def read_chunks(out_dir: Path, plan: list[tuple[int, int, int]]) -> dict[int, list[dict]]:
    """The chunks of ``plan`` already complete in ``out_dir``: chunk index -> records."""
    found = {}
    for c, s, cnt in plan:
        r = _read_chunk(_chunk_path(out_dir, c), s, cnt)
        if r is not None:
            found[c] = r
    return found


def write_chunk(out_dir: Path, chunk: int, recs: list[dict]) -> None:
    """Write one chunk's records (atomically)."""
    write_atomic(_chunk_path(out_dir, chunk), "".join(json.dumps(x) + "\n" for x in recs))


def records(start: int, ep: Any, count: int) -> list[dict]:
    """The first ``count`` episodes of a batch (an :class:`pomdpjax.simulate.Episode`
    of numpy arrays, leading axis >= ``count``) as JSON-able dicts, numbered from
    ``start``."""
    info = {k: np.asarray(v)[:count].sum(axis=1) for k, v in ep.info.items()}
    disc = np.asarray(ep.discounted_return)[:count]
    ret = np.asarray(ep.undiscounted_return)[:count]
    steps = np.asarray(ep.steps)[:count]
    term = np.asarray(ep.terminated)[:count]
    bad = np.asarray(ep.invalid_actions)[:count]
    return [{"episode": start + j, "discounted_return": float(disc[j]), "return": float(ret[j]),
             "steps": int(steps[j]), "terminated": bool(term[j]), "invalid_actions": int(bad[j]),
             "info_sum": {k: float(v[j]) for k, v in info.items()}} for j in range(count)]


def write_atomic(path: Path, text: str) -> None:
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


def write_episodes(out_dir: Path, result: Any) -> None:
    """Write ``episodes.jsonl``: every episode of ``result`` (an
    :class:`pomdpjax.simulate.EvalResult`) in order, one line each."""
    lines = []
    for j in range(int(result.index.shape[0])):
        lines.append(json.dumps({
            "episode": j, "discounted_return": float(result.discounted_returns[j]),
            "return": float(result.returns[j]), "steps": int(result.steps[j]),
            "terminated": bool(result.terminated[j]),
            "invalid_actions": int(result.invalid_actions[j]),
            "info_sum": {k: float(v[j]) for k, v in result.info_sums.items()}}) + "\n")
    write_atomic(Path(out_dir) / "episodes.jsonl", "".join(lines))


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


def write_summary(out_dir: str | os.PathLike, summary: dict) -> Path:
    """Write ``summary.json`` in ``out_dir`` (atomically) and return its path."""
    p = Path(out_dir) / "summary.json"
    write_atomic(p, json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return p
