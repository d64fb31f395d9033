"""pomdpjax.runtime: process settings applied by programs, never on import."""
import subprocess
import sys

import pytest


def _run(code: str, env_extra: dict | None = None) -> str:
    import os

    env = dict(os.environ)
    env.pop("POMDPJAX_ALLOCATOR", None)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_tune_allocator_applies_once_and_can_be_turned_off():
    code = ("import pomdpjax.runtime as r; a = r._tuned; b = r.tune_allocator(); "
            "print(a, b, r.tune_allocator())")
    got = _run(code).split()
    assert got[0] == "False"                     # importing changes nothing
    assert got[1] == got[2]                      # idempotent
    # glibc (the CI's Debian): applied; musl or others: a no-op returning False
    libc = _run("import platform; print(platform.libc_ver()[0])")
    if libc == "glibc":
        assert got[1] == "True"
    assert _run(code, {"POMDPJAX_ALLOCATOR": "default"}).split() == ["False", "False", "False"]


def test_import_changes_nothing_and_loads_the_heavy_parts_lazily():
    code = ("import os, sys; before = os.environ.get('XLA_FLAGS'); import pomdpjax; "
            "heavy = [m for m in ('pomdpjax.batch', 'pomdpjax.solvers', 'pomdpjax.solvers.pbvi', "
            "'pomdpjax.cli') if m in sys.modules]; "
            "same = os.environ.get('XLA_FLAGS') == before; "
            "solver = pomdpjax.make_solver; loaded = 'pomdpjax.solvers' in sys.modules; "
            "print(same, heavy, loaded, callable(pomdpjax.enable_compilation_cache))")
    for flags in (None, "--xla_cpu_enable_fast_math=false"):
        extra = {"POMDPJAX_XLA_DEFAULTS": "1"}
        if flags is not None:
            extra["XLA_FLAGS"] = flags
        env_out = _run(code, extra)
        assert env_out == "True [] True True", env_out


def test_enable_compilation_cache_is_one_call(tmp_path):
    code = ("import pomdpjax, jax; p = pomdpjax.enable_compilation_cache(%r); "
            "print(p, jax.config.jax_compilation_cache_dir, pomdpjax.runtime.compilation_cache_on())"
            % str(tmp_path / "jc"))
    got = _run(code).split()
    assert got == [str(tmp_path / "jc"), str(tmp_path / "jc"), "True"]
    assert (tmp_path / "jc").is_dir()
