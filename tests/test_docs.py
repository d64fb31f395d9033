"""The documentation runs as written, and stays short.

Every ```` ```python ```` block of a page in ``RUNNABLE`` is executed, in order, in
one namespace per page (a page's later blocks may use its earlier ones), with
stdout captured. Blocks fenced ```` ```py ```` or ```` ```text ```` are shown,
not run (fragments, or examples that need the shared model files or minutes of
compute). Every ```` ```python ```` block of every other page is at least
compiled, so a syntax error in the docs fails here.

Sizes: every page of ``docs/`` under 12 KB, ``BENCHMARKS.md`` under 30 KB.
"""
from __future__ import annotations

import contextlib
import io
import math
import re
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RUNNABLE = ("own_model.md", "core.md", "rl.md")
_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)

PAGE_LIMIT = 12_000          # bytes: "under 12 KB" read strictly
BENCHMARKS_LIMIT = 30_000


def python_blocks(path: Path) -> list[str]:
    """The ```` ```python ```` blocks of a Markdown file, in order."""
    return _FENCE.findall(path.read_text(encoding="utf-8"))


def run_page(path: Path) -> tuple[dict, str]:
    """Execute a page's python blocks in one module namespace; (namespace, stdout).

    The namespace is a registered module (dataclasses look their class's module
    up in ``sys.modules``), and the blocks are compiled without this file's
    ``__future__`` flags, as a user's script would be.
    """
    module = types.ModuleType(f"docs_{path.stem}")
    sys.modules[module.__name__] = module
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            for i, block in enumerate(python_blocks(path)):
                code = compile(block, f"{path.name}[block {i}]", "exec", dont_inherit=True)
                exec(code, module.__dict__)  # noqa: S102 - the docs' own examples
    finally:
        sys.modules.pop(module.__name__, None)
    return module.__dict__, out.getvalue()


def test_runnable_pages_have_python_blocks():
    for name in RUNNABLE:
        assert python_blocks(DOCS / name), f"{name} has no ```python block to run"


def test_every_python_block_compiles():
    for page in sorted(DOCS.glob("*.md")):
        for i, block in enumerate(python_blocks(page)):
            compile(block, f"{page.name}[block {i}]", "exec", dont_inherit=True)


@pytest.mark.slow
def test_own_model_examples_run_and_give_sane_returns():
    ns, out = run_page(DOCS / "own_model.md")
    # Rewards are -10 (hungry) and -5 (feed) at most each step, gamma = 0.9:
    # every discounted return lies in [-15 / (1 - 0.9), 0].
    for name in ("res_a", "res_b", "res_c", "res_d"):
        s = ns[name].summary
        m = float(s["mean_discounted_return"])
        assert math.isfinite(m) and -150.0 <= m <= 0.0, (name, m)
        assert s["episodes"] == 20, (name, s["episodes"])
    # The exact update after ignoring a sated baby that cries:
    # P(hungry) = 0.1 * 0.8 / (0.1 * 0.8 + 0.9 * 0.1) = 8 / 17.
    probs = ns["b1"].probs
    assert abs(float(probs[1]) - 8 / 17) < 1e-5, probs
    # Planning beats both trivial policies over 20 steps: never feeding earns
    # about -36 in expectation (-10 sum_t 0.9^t (1 - 0.9^t)), always feeding -43.9.
    for name in ("res_a", "res_b", "res_d"):
        assert float(ns[name].summary["mean_discounted_return"]) > -30.0, name
    assert "tabular + VI:" in out


def test_core_example_runs():
    ns, out = run_page(DOCS / "core.md")
    s = ns["res"].summary
    # Tiger's random policy: -1/3 + 2/3 * (10 - 100)/2 = -30.33 a step in
    # expectation, so the mean discounted return over 100 steps is near -600.
    m = float(s["mean_discounted_return"])
    assert math.isfinite(m) and -700.0 < m < -500.0, m
    assert out.strip(), "the example prints its result"


def test_docs_pages_are_short():
    pages = sorted(DOCS.glob("*.md"))
    assert pages
    big = {p.name: p.stat().st_size for p in pages if p.stat().st_size >= PAGE_LIMIT}
    assert not big, f"docs pages over {PAGE_LIMIT} bytes: {big}"


def test_benchmarks_md_is_short():
    size = (ROOT / "BENCHMARKS.md").stat().st_size
    assert size < BENCHMARKS_LIMIT, f"BENCHMARKS.md is {size} bytes (limit {BENCHMARKS_LIMIT})"


@pytest.mark.parametrize("page", sorted(p.name for p in DOCS.glob("*.md")))
def test_relative_links_resolve(page):
    text = (DOCS / page).read_text(encoding="utf-8")
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target or target.startswith("mailto:"):
            continue
        assert (DOCS / target).resolve().exists(), f"{page}: broken link {target}"


def test_benchmarks_sections_named_in_docs_exist():
    """A page that says "BENCHMARKS.md, *Section*" names a heading of BENCHMARKS.md."""
    headings = [h.strip() for h in re.findall(r"^## (.+)$",
                                              (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8"),
                                              re.M)]
    for page in sorted(DOCS.glob("*.md")):
        text = " ".join(page.read_text(encoding="utf-8").split())
        for name in re.findall(r"BENCHMARKS\.md, \*([^*]+)\*", text):
            assert any(h.startswith(name) for h in headings), f"{page.name}: no section {name!r}"
