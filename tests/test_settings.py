"""Typed solver settings: checked names, types and ranges in the Python API and on
the command line; a user's own model from the shell (``--env module:factory``)."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

import pomdpjax as pj
from pomdpjax import cli
from pomdpjax.solvers import Setting, SettingsError, solver_config, solver_spec

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("given, needle", [
    ({"sims": 50}, "unknown setting 'sims' for solver 'pouct'; did you mean 'num_sims'?"),
    ({"simulations": 50}, "did you mean 'num_sims'?"),
    ({"max_dept": 3}, "did you mean 'max_depth'?"),
    ({"exploration_const": "big"}, "pouct setting 'exploration_const' must be a number >= 0, "
                                   "got 'big'"),
    ({"num_sims": 10.5}, "pouct setting 'num_sims' must be a positive integer, got 10.5"),
    ({"num_sims": 0}, "must be a positive integer, got 0"),
    ({"num_sims": True}, "must be a positive integer, got True"),
    ({"discount": 1.5}, "must be a number in (0, 1], got 1.5"),
    ({"reuse_tree": "maybe"}, "must be true or false"),
])
def test_make_solver_rejects_bad_settings_naming_them(given, needle):
    with pytest.raises(SettingsError) as e:
        pj.make_solver("pouct", pj.make("tiger"), given)
    assert needle in str(e.value)
    if "unknown" in needle:
        assert "num_sims" in str(e.value) and "max_depth" in str(e.value)   # the valid ones


def test_config_is_typed_frozen_and_complete():
    cfg = solver_config("pouct", {"num_sims": "200", "reuse_tree": "true"})
    assert cfg.num_sims == 200 and isinstance(cfg.num_sims, int) and cfg.reuse_tree is True
    assert cfg.max_depth == solver_spec("pouct").settings[1].default   # absent: the default
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.num_sims = 3
    assert solver_config("pbvi", {"upper_bound": "fib"}).upper_bound == "fib"
    with pytest.raises(SettingsError, match="one of auto, sawtooth, fib"):
        solver_config("pbvi", {"upper_bound": "hull"})
    with pytest.raises(ValueError, match=r"unknown solver 'pouc'; valid names: .*\(did you mean 'pouct'\?\)"):
        solver_config("pouc")


def test_the_registry_entry_carries_what_the_solver_needs():
    assert solver_spec("pomcp").particle_belief and solver_spec("pomcp").tree
    assert not solver_spec("pouct").particle_belief
    assert solver_spec("porollout").rollout and not solver_spec("porollout").tree
    assert solver_spec("pbvi").kind == "offline" and solver_spec("pbvi").enumerable
    assert "horizon" in solver_spec("vi").setting_names
    assert "max_beliefs" in solver_spec("pbvi").setting_names


def test_a_users_solver_registers_with_its_settings():
    def factory(model, cfg):
        return pj.fixed_sequence_policy([cfg.action])

    pj.register_solver("always", factory, (Setting("action", int, 0, "the action", minimum=0),))
    try:
        tiger = pj.make("tiger")
        planner = pj.make_solver("always", tiger, {"action": 1})
        b0 = pj.Histogram.from_model(tiger)
        action, _, _ = planner.plan(jax.random.key(0), tiger, b0,
                                    planner.init(jax.random.key(1), tiger, b0))
        assert int(action) == 1
        with pytest.raises(SettingsError, match="did you mean 'action'"):
            pj.make_solver("always", pj.make("tiger"), {"actoin": 1})
    finally:
        from pomdpjax.solvers import registry
        registry._SOLVERS.pop("always")


@pytest.mark.parametrize("argv, needle", [
    (["eval", "--solver", "qmdp", "--num-sims", "5"],
     "--num-sims does not apply to qmdp (its settings: time_limit, tol)"),
    (["eval", "--solver", "random", "--max-depth", "5"], "--max-depth does not apply to random"),
    (["eval", "--env", "lightdark", "--solver", "qmdp", "--episodes", "2"],
     "--solver qmdp cannot run on --env lightdark"),
    (["eval", "--solver", "pouct", "--time-per-step", "0.1", "--solver", "qmdp"],
     "--time-per-step applies to the tree-search solvers"),
    (["solve", "tiger", "--solver", "vi", "--max-beliefs", "4"],
     "--max-beliefs does not apply to vi"),
    (["eval", "--env", "tests.cli_models:not_a_model"], "must return a pomdpjax model"),
    (["eval", "--env", "tests.no_such_module:f"], "cannot import tests.no_such_module"),
])
def test_cli_settings_a_solver_does_not_take_are_errors(argv, needle, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    monkeypatch.chdir(REPO)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("argv, needle", [
    (["eval", "--sims", "5"], "unrecognized arguments: --sims 5 (did you mean --num-sims?)"),
    (["solve", "tiger", "--particles", "5"], "(did you mean --max-beliefs?)"),
    (["eval", "--solver", "pouct", "--exploration-const", "big"],
     "--exploration-const must be a number >= 0, got 'big'"),
    (["eval", "--upper-bound", "hull"], "--upper-bound must be one of auto, sawtooth, fib, got 'hull'"),
])
def test_cli_misspelt_or_mistyped_flags_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    assert needle in capsys.readouterr().err


def test_config_file_settings_are_checked(tmp_path, capsys):
    cfg = tmp_path / "job.toml"
    cfg.write_text('[solver]\nname = "pouct"\nsimulations = 50\n')
    assert cli.main(["eval", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "--config: setting 'simulations' does not apply to pouct" in err
    assert "did you mean 'num_sims'?" in err


def test_help_and_list_show_each_solvers_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert ("--num-sims NUM_SIMS simulations per step (default: despot 100; pft 1000; pomcp 1000; "
            "pomcpow 1000; porollout 1000; pouct 1000; search3d-pouct 400)") in text
    assert "UCB1 exploration constant c (default:" in text
    assert "seconds for the offline solve (default: fib until converged; pbvi 10;" in text
    assert cli.main(["eval", "--list"]) == 0
    out = capsys.readouterr().out
    assert "pouct: PO-UCT" in out and "rollout_policy (Python only)" in out
    assert "pbvi: point-based" in out and "max_beliefs" in out


def _run(args, tmp_path):
    env = dict(os.environ, POMDPJAX_CACHE_DIR=str(tmp_path / "cache"))
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    return subprocess.run([sys.executable, "-m", "pomdpjax", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)


def test_eval_a_users_module_factory_end_to_end(tmp_path):
    p = _run(["eval", "--env", "tests.cli_models:make_model", "--solver", "qmdp",
              "--episodes", "64", "--max-steps", "10", "--devices", "1", "--json", "--quiet"],
             tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout)
    assert res["env"] == "tests.cli_models:make_model" and res["episodes"] == 64
    # feeding costs 5 or 15, a hungry baby 10 a step: any policy's return is in [-150, 0]
    assert -150.0 <= res["mean_discounted_return"] <= 0.0


def test_solve_a_users_module_factory_and_its_belief(capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    assert cli.main(["solve", "tests.cli_models:make_model", "--solver", "fib", "--json",
                     "--no-cache"]) == 0
    assert json.loads(capsys.readouterr().out)["upper"] <= 0.0
    from pomdpjax.cli import eval as eval_cmd

    model, belief_factory = eval_cmd.load_env("tests.cli_models:make_model_and_belief")
    b = belief_factory(None, model)
    assert [round(float(x), 3) for x in b.probs] == [0.2, 0.8]


def test_time_per_step_plans_by_the_clock(capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    job = ["eval", "--env", "tiger", "--solver", "pouct", "--time-per-step", "0.02",
           "--max-depth", "3", "--episodes", "2", "--max-steps", "3", "--json", "--quiet",
           "--no-cache"]
    assert cli.main(job) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 2 and res["total_steps"] == 6 and res["time_per_step"] == 0.02
    assert res["total_sims"] >= 6                       # at least one chunk a step
    assert res["settings"]["time_per_step"] == 0.02
    assert cli.main([*job, "--reuse-tree"]) == 2
    assert "drop --reuse-tree" in capsys.readouterr().err


def test_a_flag_means_one_thing_across_solvers():
    """A setting name shared by several solvers has one type and one set of choices:
    the command line's flag never changes meaning with the solver."""
    from pomdpjax.solvers import list_solvers, solver_spec

    seen: dict[str, tuple] = {}
    for name in list_solvers():
        for s in solver_spec(name).settings:
            sig = (s.type, s.choices)
            assert seen.setdefault(s.name, (name,) + sig)[1:] == sig, (s.name, name, seen[s.name])
