"""Test-session setup: commands run in-process (``cli.main([...])``) switch on the
persistent compilation cache; point it at a temporary folder, removed at exit,
instead of the user's ``~/.cache/pomdpjax/jax``."""
import atexit
import os
import shutil
import tempfile

if "POMDPJAX_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="pomdpjax-test-cache-")
    os.environ["POMDPJAX_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# The suite is a program: it applies the process settings that `python -m pomdpjax`
# applies (importing pomdpjax sets none), before JAX's first computation.
import pomdpjax.runtime as _runtime  # noqa: E402

_runtime.xla_cpu_defaults()
