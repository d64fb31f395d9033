"""The ``solve`` subcommand (pomdpjax.cli.solve) and ``eval --solver`` wiring."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from pomdpjax import cli
from pomdpjax.cli import solve as offline_cli
from pomdpjax.solvers.alpha import AlphaVectorPolicy

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"


def _run(argv, capsys):
    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _tiger_file():
    f = DATA / "Tiger.pomdp"
    if not f.exists():
        pytest.skip(f"{f} is absent")
    return str(f)


def test_solve_fib_json_on_file(capsys):
    rc, out, _ = _run(["solve", _tiger_file(), "--solver", "fib", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert d["solver"] == "fib" and d["lower"] is None
    assert d["upper"] >= 19.3721 - 1e-4   # SARSOP's upper bound on Tiger
    assert d["wall_s"] > 0 and d["num_vectors"] == 3


def test_solve_vi_horizon_table_and_out(tmp_path, capsys):
    out_file = tmp_path / "tiger.npz"
    rc, out, _ = _run(["solve", "tiger", "--solver", "vi", "--horizon", "2",
                       "--out", str(out_file)], capsys)
    assert rc == 0
    assert "policy value at b0" in out and "-1.9500" in out
    pol = AlphaVectorPolicy.load(out_file)
    assert float(pol.value(np.array([0.5, 0.5], np.float32))) == pytest.approx(-1.95, abs=1e-5)


@pytest.mark.parametrize("argv, message", [
    (["solve", "tiger", "--solver", "nope"], "unknown offline solver"),
    (["solve", "missing-file.pomdp"], "file not found"),
    (["solve", "not-an-env"], "neither a .pomdp/.pomdpx file nor an environment"),
])
def test_solve_bad_input_exit_2(argv, message, capsys):
    rc, _, err = _run(argv, capsys)
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flag, value", [("--time-limit", "0"), ("--time-limit", "-3"),
                                         ("--time-limit", "nan"), ("--horizon", "0"),
                                         ("--horizon", "-2")])
def test_solve_non_positive_limits_rejected(flag, value, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["solve", "tiger", "--solver", "vi", flag, value])
    assert e.value.code == 2
    assert "positive" in capsys.readouterr().err


def test_run_rejects_time_limit_set_programmatically(capsys):
    args = argparse.Namespace(file="tiger", solver="pbvi", time_limit=-1.0, horizon=None,
                              max_beliefs=None, seed=0, renormalize=False, out=None, json=True)
    assert offline_cli.run(args) == 2
    assert "--time-limit must be a positive" in capsys.readouterr().err


def test_solve_is_wired_into_main_cli(capsys):
    from pomdpjax import cli

    rc = cli.main(["solve", "tiger", "--solver", "qmdp", "--json"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["upper"] == pytest.approx(189.0, abs=1e-3)


def test_eval_offline_solver_through_registry(capsys):
    from pomdpjax import cli

    rc = cli.main(["eval", "--env", "tiger", "--solver", "qmdp", "--episodes", "50",
                   "--max-steps", "20", "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["solver"] == "qmdp" and d["episodes"] == 50
    # the planner records V_QMDP(b) >= Q(listen) = 189 at every belief
    assert d["mean_value"] >= 189.0 - 1e-2


def test_solve_uses_the_compilation_cache(tmp_path):
    """``solve`` writes compiled programs to ``--cache-dir`` (a second solve of the
    same file loads them instead of compiling); ``--no-cache`` writes nothing."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    base = [sys.executable, "-m", "pomdpjax", "solve", "tiger", "--solver", "qmdp", "--json"]
    used, unused = tmp_path / "cache", tmp_path / "none"
    p = subprocess.run(base + ["--cache-dir", str(used)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["upper"] >= 19.37
    assert any(used.iterdir())
    p = subprocess.run(base + ["--cache-dir", str(unused), "--no-cache"], capture_output=True,
                       text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert not unused.exists()


def test_solve_upper_bound_flag(capsys):
    rc, out, _ = _run(["solve", "tiger", "--solver", "pbvi", "--time-limit", "20",
                       "--upper-bound", "fib", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert d["upper_kind"] == "fib+lookahead" and d["upper_points"] == 0
    assert d["lower"] <= 19.3721 + 1e-3 <= d["upper"]
    with pytest.raises(SystemExit) as e:
        cli.main(["solve", "tiger", "--upper-bound", "hull"])
    assert e.value.code == 2
    assert "--upper-bound" in capsys.readouterr().err


def test_solve_policy_vectors_flag(capsys):
    rc, out, _ = _run(["solve", "tiger", "--solver", "pbvi", "--time-limit", "20",
                       "--upper-bound", "fib", "--policy-vectors", "final", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert d["num_vectors"] == d["policy_vectors"] == d["vectors"]
    rc, out, _ = _run(["solve", "tiger", "--solver", "pbvi", "--time-limit", "20",
                       "--upper-bound", "fib", "--json"], capsys)
    d2 = json.loads(out)
    assert d2["num_vectors"] == d2["policy_vectors"] > d2["vectors"]        # the archive
    assert d2["lower"] == d["lower"]
