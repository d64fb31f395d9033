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
* XLA:CPU's older loop emitters (``--xla_cpu_use_fusion_emitters=false`` added to
  ``XLA_FLAGS`` unless it names the flag already): a small program compiles in
  about half the time, the suite in about two thirds; every test passes on both.
  ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=true`` runs it on the default emitters.
  The subprocesses the tests start (the command line, scripts) get the same
  choice through ``TEST_SUBPROCESS_XLA_FLAGS``.
* ``make test`` distributes by ``--dist worksteal`` (files stay together, so
  their module fixtures compile once); under ``--dist load`` tests marked
  ``slow`` are collected first (see :func:`pytest_collection_modifyitems`).
"""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")   # before JAX is imported
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_use_fusion_emitters=false").strip()
# Subprocesses start from XLA_FLAGS without the test process's device settings but
# with its emitter choice: tests set ``env["XLA_FLAGS"]`` to this.
os.environ["TEST_SUBPROCESS_XLA_FLAGS"] = " ".join(
    f for f in os.environ["XLA_FLAGS"].split() if "xla_cpu_use_fusion_emitters" in f)

if "POMDPJAX_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="pomdpjax-test-cache-")
    os.environ["POMDPJAX_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# The suite is a program: it applies the process settings that `python -m pomdpjax`
# applies (importing pomdpjax sets none), before JAX's first computation.
import pomdpjax.runtime as _runtime  # noqa: E402

_runtime.xla_cpu_defaults()
_runtime.enable_compilation_cache(os.environ["POMDPJAX_CACHE_DIR"])


def pytest_collection_modifyitems(config, items):
    """Under ``--dist load``, tests marked ``slow`` run first (the sort is stable):
    the workers then finish together, not one idle while the other runs a long
    test collected last. Other modes keep the files' order."""
    if getattr(config.option, "dist", "no") == "load":
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)
