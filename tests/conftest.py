"""Test-session setup.

* The persistent compilation cache is on for the whole session, in a temporary
  folder removed at exit (not the user's ``~/.cache/pomdpjax/jax``): tests that
  build the same program (same model, settings and shapes) through different
  closures, and the commands the tests start in subprocesses, load it instead of
  compiling it again.
* XLA's optimisation passes are off (``JAX_DISABLE_MOST_OPTIMIZATIONS=1``, inherited
  by subprocesses and notebook kernels): the suite's programs are small and
  compile-bound (about a quarter less CPU time on the tree-search tests), and
  results agree with optimised programs to float rounding. Set
  ``JAX_DISABLE_MOST_OPTIMIZATIONS=0`` to run the suite on optimised programs.
"""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")   # before JAX is imported

if "POMDPJAX_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="pomdpjax-test-cache-")
    os.environ["POMDPJAX_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# The suite is a program: it applies the process settings that `python -m pomdpjax`
# applies (importing pomdpjax sets none), before JAX's first computation.
import pomdpjax.runtime as _runtime  # noqa: E402

_runtime.xla_cpu_defaults()
_runtime.enable_compilation_cache(os.environ["POMDPJAX_CACHE_DIR"])
