"""pomdpjax.runtime: process settings applied by programs, never on import."""
import subprocess
import sys

import pytest


def _run(code: str, env_extra: dict | None = None) -> str:
    import os

    env = dict(os.environ)
    env.pop("POMDPJAX_ALLOCATOR", None)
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
