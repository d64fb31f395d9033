"""Parse (and write) times of the shared model files; prints one JSON object.

    python benchmarks/io_formats.py [--repeats 3]

For each file in ../shared/data/pomdp: the model kind and sizes, the best and
median wall time of ``load_model`` over the repeats (the first, which includes
importing and JAX's first array transfers, is reported apart as ``first_s``),
and for .pomdp files the time to write the model back and read the text again.
"""
from __future__ import annotations

import argparse
import io
import json
import statistics
import time
from pathlib import Path

from pomdpjax.models.io import load_model, read_pomdp, write_pomdp
from pomdpjax.models.sparse import SparseTabularPOMDP

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pomdp"


def timed(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if not DATA.is_dir():
        raise SystemExit(f"shared data folder {DATA} is absent")
    results = {}
    for path in sorted(DATA.iterdir()):
        if path.suffix not in (".pomdp", ".pomdpx"):
            continue
        t0 = time.perf_counter()
        model = load_model(path)
        first = time.perf_counter() - t0
        model, times = timed(lambda: load_model(path), args.repeats)
        sparse = isinstance(model, SparseTabularPOMDP)
        row = {"kind": type(model).__name__, "states": model.num_states, "actions": model.num_actions,
               "observations": model.num_obs, "first_s": first, "parse_best_s": min(times),
               "parse_median_s": statistics.median(times), "bytes": path.stat().st_size}
        if sparse:
            row["successors_K"] = model.num_successors
        if path.suffix == ".pomdp":
            buf = io.StringIO()
            t0 = time.perf_counter()
            write_pomdp(model, buf)
            row["write_s"] = time.perf_counter() - t0
            text = buf.getvalue()
            _, rt = timed(lambda: read_pomdp(io.StringIO(text)), args.repeats)
            row["reread_best_s"] = min(rt)
        results[path.name] = row
    print(json.dumps({"benchmark": "io_formats", "repeats": args.repeats, "files": results}, indent=1))


if __name__ == "__main__":
    main()
