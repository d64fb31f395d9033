"""The command line: the eval contract, output files, config files, bad input,
two processes under jax.distributed, kill-and-resume.

Runs that compute go through subprocesses (as a user runs them), sharing one
compilation cache directory so that identical programs compile once."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pomdpjax import batch, cli

REPO = Path(__file__).resolve().parents[1]
CONTRACT = ("env", "solver", "episodes", "mean_discounted_return", "stderr", "mean_steps",
            "env_steps_per_s", "compile_s", "wall_s")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("jax-cache")


def _env(cache_dir) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    env["POMDPJAX_CACHE_DIR"] = str(cache_dir)
    return env


def _run(args, cache_dir, timeout=240, **kw):
    return subprocess.run([sys.executable, "-m", "pomdpjax", *map(str, args)],
                          env=_env(cache_dir), capture_output=True, text=True, timeout=timeout,
                          cwd=REPO, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- outputs

def test_json_contract_out_dir_and_plot(tmp_path, cache_dir):
    out = tmp_path / "run"
    nocache = tmp_path / "nocache"
    env = _env(cache_dir)
    env["POMDPJAX_CACHE_DIR"] = str(nocache)
    p = subprocess.run([sys.executable, "-m", "pomdpjax", "eval", "--env", "tiger", "--solver",
                        "random", "--episodes", "40", "--max-steps", "10", "--chunk-size", "16",
                        "--devices", "1", "--json", "--out", str(out), "--plot", "--no-cache"],
                       env=env, capture_output=True, text=True, timeout=240, cwd=REPO)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout)
    for k in CONTRACT:
        assert k in res, k
    assert res["env"] == "tiger" and res["solver"] == "random" and res["episodes"] == 40
    assert res["mean_steps"] == 10.0  # the random policy never ends Tiger early
    assert res["devices"] == 1 and res["chunk_size"] == 16
    assert "40/40 episodes" in p.stderr and "ep/s" in p.stderr  # the progress bar
    eps = batch.load_episodes(out / "episodes.jsonl")
    assert [e["episode"] for e in eps] == list(range(40))
    mean = sum(e["discounted_return"] for e in eps) / 40
    assert mean == pytest.approx(res["mean_discounted_return"], rel=1e-5)
    assert json.loads((out / "summary.json").read_text())["episodes"] == 40
    assert len(list((out / "chunks").glob("chunk-*.jsonl"))) == 3
    assert (out / "returns.png").read_bytes()[:4] == b"\x89PNG"
    assert not nocache.exists() or not any(nocache.iterdir())  # --no-cache wrote nothing



@pytest.mark.slow
def test_cores_flag_sets_one_device_per_core(tmp_path, cache_dir):
    p = _run(["eval", "--env", "tiger", "--solver", "random", "--episodes", "8", "--max-steps",
              "5", "--cores", "1", "--json", "--quiet"], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["devices"] == 1      # the default --devices follows --cores
    p = _run(["solve", "tiger", "--solver", "fib", "--cores", "1", "--json"], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["upper"] >= 19.3721 - 1e-4
    p = _run(["eval", "--env", "tiger", "--cores", "0"], cache_dir)
    assert p.returncode == 2 and "--cores must be a positive integer" in p.stderr

def test_config_file_table_and_cache(tmp_path, cache_dir):
    cfg = tmp_path / "job.toml"
    cfg.write_text('env = "tiger"\nepisodes = 20\nmax_steps = 6\nseed = 3\n\n'
                   '[solver]\nname = "random"\n')
    own_cache = tmp_path / "cache"
    env = _env(cache_dir)
    env["POMDPJAX_CACHE_DIR"] = str(own_cache)
    p = subprocess.run([sys.executable, "-m", "pomdpjax", "eval", "--config", str(cfg),
                        "--episodes", "24", "--devices", "1", "--quiet"],
                       env=env, capture_output=True, text=True, timeout=240, cwd=REPO)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = dict(re.split(r"\s{2,}", line.strip(), maxsplit=1) for line in p.stdout.splitlines())
    assert rows["environment"] == "tiger"
    assert rows["episodes"].startswith("24 on 1 device(s)")  # the flag overrides the file
    for row in ("discounted return", "95% interval", "mean steps", "planning time / step",
                "compile s", "wall s"):
        assert row in rows, row
    assert "±" in rows["discounted return"]
    assert rows["mean steps"] == "6.00"  # from the file
    assert p.stderr == ""  # --quiet: no progress bar
    assert any(own_cache.iterdir())  # the persistent compilation cache was written


def test_list_and_solve_registration(capsys):
    assert cli.main(["eval", "--list"]) == 0
    out = capsys.readouterr().out
    assert "tiger" in out and "random" in out
    sub = cli.build_parser()._subparsers._group_actions[0].choices
    assert "eval" in sub
    assert "solve" in sub
    assert "num_sims" in out and "exploration_const" in out   # each solver's settings table


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("argv, needle", [
    (["--env", "nosuchenv"], "unknown environment 'nosuchenv'; valid names: "),
    (["--solver", "nosuchsolver"], "unknown solver 'nosuchsolver'; valid names: "),
    (["--env", "missing/model.pomdp"], "file not found: missing/model.pomdp"),
    (["--config", "missing.toml"], "--config: file not found"),
    (["--resume"], "--resume needs --out"),
    (["--coordinator", "127.0.0.1:1"], "go together"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "127.0.0.1:5", "--num-processes", "2", "--process-id", "2"],
     "--process-id must be in [0, 2)"),
    (["--env", "tiger", "--solver", "pomcp", "--rollout", "knowledge"],
     "environment 'tiger' has no domain-knowledge rollout; environments with one: "
     "rocksample-{n}-{k}, search3d-{n}n-{k}k, tag"),
    (["--env", "tag", "--solver", "random", "--rollout", "knowledge"],
     "--rollout applies to the tree-search solvers (pouct, pomcp, pomcpow, pft, porollout, "
     "despot), not 'random'"),
    (["--env", "tiger", "--solver", "porollout", "--reuse-tree"],
     "--reuse-tree does not apply to porollout (its settings: num_sims, max_depth, discount)"),
    (["--env", "tiger", "--solver", "porollout", "--max-obs", "1"],
     "--max-obs does not apply to porollout (its settings: num_sims, max_depth, discount)"),
    (["--env", "rocksample-7-8", "--solver", "pomcp", "--belief", "exact"],
     "--belief exact: pomcp needs the particle belief"),
    (["--env", "lightdark", "--solver", "pouct", "--belief", "exact"],
     "environment 'lightdark' has no exact belief; environments with one: loadunload, "
     "rocksample-{n}-{k}, simple-lightdark, tag, tiger"),
])
def test_bad_input_is_one_line_and_status_2(argv, needle, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    assert cli.main(["eval", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and err.startswith("pomdpjax: error: ")


def test_unknown_names_list_the_valid_ones(capsys):
    assert cli.main(["eval", "--env", "nosuchenv"]) == 2
    err = capsys.readouterr().err
    assert "tiger" in err and "rocksample-{n}-{k}" in err
    assert cli.main(["eval", "--solver", "nosuchsolver"]) == 2
    err = capsys.readouterr().err
    assert "random" in err and "pomcp" in err


@pytest.mark.parametrize("body, needle", [
    ("episodes = 0\n", "episodes must be a positive integer, got 0"),
    ("episodes = -4\n", "episodes must be a positive integer, got -4"),
    ("bogus = 1\n", "unknown key(s) bogus"),
    ("env = [\n", "not valid TOML"),
    ("[solver]\nsims = 3\n", "needs a name"),
    ('belief = "fancy"\n', "--belief must be one of default, exact, got 'fancy'"),
    ('env = "lightdark"\nsolver = "pouct"\nbelief = "exact"\n',
     "environment 'lightdark' has no exact belief"),
])
def test_bad_config(tmp_path, capsys, body, needle):
    cfg = tmp_path / "c.toml"
    cfg.write_text(body)
    assert cli.main(["eval", "--config", str(cfg)]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "-3", "many"])
def test_non_positive_episodes_exit_2(value, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["eval", "--episodes", value])
    assert e.value.code == 2
    assert "--episodes must be" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [
    (["--episodes", "0"], "--episodes must be a positive integer, got 0"),
    (["--env", "nosuchenv"], "valid names: "),
    (["--env", "no/such/file.pomdpx"], "file not found"),
    (["--coordinator", "127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
      "--coordinator-timeout", "1"], "unreachable after 1 s"),
])
def test_bad_input_from_a_shell_has_no_traceback(argv, needle, cache_dir):
    port = _free_port()
    t0 = time.monotonic()
    p = _run(["eval", *[a.format(port=port) for a in argv]], cache_dir, timeout=60)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr
    assert time.monotonic() - t0 < 50


# ----------------------------------------------------------------------------- processes

@pytest.mark.slow
def test_two_processes_equal_one_process_episode_by_episode(tmp_path, cache_dir):
    common = ["eval", "--env", "tiger", "--solver", "random", "--episodes", "150",
              "--max-steps", "12", "--seed", "9", "--chunk-size", "20", "--quiet", "--json"]
    port = _free_port()
    shared = tmp_path / "shared"
    dist = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
            "--coordinator-timeout", "60", "--devices", "1", "--out", str(shared)]
    procs = [subprocess.Popen([sys.executable, "-m", "pomdpjax", *common, *dist,
                               "--process-id", str(i)], env=_env(cache_dir), cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [o[1][-1500:] for o in outs]
    res = json.loads(outs[0][0])
    assert res["processes"] == 2 and res["devices"] == 2 and res["episodes"] == 150
    assert outs[1][0] == ""  # process 1 reports nothing on stdout
    # Each process wrote its own chunks: 0, 2, 4, 6 by process 0; 1, 3, 5, 7 by process 1.
    assert len(list((shared / "chunks").glob("chunk-*.jsonl"))) == 8

    single = tmp_path / "single"
    p = _run([*common, "--devices", "2", "--out", single], cache_dir)
    assert p.returncode == 0, p.stderr[-1500:]
    one = json.loads(p.stdout)
    a = batch.load_episodes(shared / "episodes.jsonl")
    b = batch.load_episodes(single / "episodes.jsonl")
    assert len(a) == 150 and a == b  # episode by episode, bit for bit
    assert res["mean_discounted_return"] == one["mean_discounted_return"]


@pytest.mark.slow
def test_kill_and_resume_gives_the_same_results(tmp_path, cache_dir):
    common = ["eval", "--env", "tiger", "--solver", "random", "--episodes", "240",
              "--max-steps", "1500", "--chunk-size", "6", "--devices", "1", "--quiet",
              "--json", "--seed", "4"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "pomdpjax", *common, "--out", str(killed)],
                            env=_env(cache_dir), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    chunks = killed / "chunks"
    deadline = time.monotonic() + 200
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if chunks.exists() and len(list(chunks.glob("chunk-*.jsonl"))) >= 2:
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.communicate(timeout=30)
    kept = len(list(chunks.glob("chunk-*.jsonl")))
    assert kept >= 2, "the run was killed before any chunk finished"
    assert kept < 40 and not (killed / "episodes.jsonl").exists(), "the run finished too soon"

    p = _run([*common, "--out", killed, "--resume"], cache_dir)
    assert p.returncode == 0, p.stderr[-1500:]
    resumed = json.loads(p.stdout)
    assert resumed["resumed_episodes"] == 6 * kept  # nothing finished is recomputed
    assert resumed["resumed_episodes"] + resumed["computed_episodes"] == 240

    clean = tmp_path / "clean"
    p = _run([*common, "--out", clean], cache_dir)
    assert p.returncode == 0, p.stderr[-1500:]
    assert batch.load_episodes(killed / "episodes.jsonl") == \
        batch.load_episodes(clean / "episodes.jsonl")
    assert resumed["mean_discounted_return"] == json.loads(p.stdout)["mean_discounted_return"]



def test_run_directory_guards(tmp_path, capsys, monkeypatch):
    # In-process: both refusals happen before anything is compiled.
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    job = ["eval", "--env", "tiger", "--episodes", "12", "--max-steps", "3", "--quiet",
           "--no-cache", "--out", str(tmp_path)]
    assert cli.main(job) == 0
    capsys.readouterr()
    assert cli.main(job) == 2
    err = capsys.readouterr().err
    assert "already holds a run; pass --resume" in err and len(err.splitlines()) == 1
    assert cli.main([*job, "--seed", "5", "--resume"]) == 2
    assert "cannot resume" in capsys.readouterr().err
    assert cli.main([*job, "--resume"]) == 0  # the same job: nothing to compute
    assert "resumed episodes" in capsys.readouterr().out


def test_max_obs_narrows_the_tables_and_a_full_table_is_flagged(capsys):
    # Tiger has two observations: a table one wide cannot hold both, and the
    # command says so (in its JSON and on stderr), never silently.
    from pomdpjax.solvers import solver_config

    cfg = solver_config("pouct", {"max_obs": 2, "reuse_tree": None})
    assert cfg.max_obs == 2 and cfg.reuse_tree is True      # the registry keeps the subtree
    job = ["eval", "--env", "tiger", "--solver", "pouct", "--num-sims", "16", "--max-depth", "3",
           "--max-obs", "1", "--episodes", "2", "--max-steps", "2", "--devices", "1",
           "--json", "--quiet", "--no-cache"]
    assert cli.main(job) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["settings"]["max_obs"] == 1
    assert res["tree_full_steps"] == res["total_steps"] == 4
    assert "--max-obs" in cap.err and "full" in cap.err


DATA = REPO / ".." / "shared" / "data" / "pomdp"


def test_eval_on_a_model_file(cache_dir):
    path = DATA / "Tiger.pomdp"
    if not path.exists():
        pytest.skip(f"shared model files not found at {DATA}")
    p = _run(["eval", "--env", path, "--solver", "random", "--episodes", "16",
              "--max-steps", "5", "--devices", "1", "--json", "--quiet"], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout)
    assert res["episodes"] == 16 and res["mean_steps"] == 5.0
    assert res["env"] == str(path)


@pytest.mark.slow
def test_knowledge_rollout_plans_on_the_agent_model(tmp_path, cache_dir):
    """``--rollout knowledge``: the agent plans on the environment's knowledge model
    (RockSample: history statistics, legal moves only) and rolls out with its
    preferred actions; the environment keeps the plain rules."""
    import pomdpjax as pj
    from pomdpjax.envs import rocksample as rs

    model = pj.make("rocksample-4-2")
    from pomdpjax.cli import eval as eval_cmd
    from pomdpjax.solvers import solver_config

    job = {"env": "rocksample-4-2", "solver": "pomcp", "rollout": "knowledge",
           "config": solver_config("pomcp")}
    agent, cfg = eval_cmd.agent_and_config(job, model)
    assert isinstance(agent, rs.RockSampleKnowledge)
    assert agent.base.legal_moves_only and not model.legal_moves_only
    assert callable(cfg.rollout_policy)
    assert eval_cmd.agent_and_config({**job, "rollout": "random"}, model)[0] is model

    out = tmp_path / "run"
    p = _run(["eval", "--env", "rocksample-4-2", "--solver", "pomcp", "--num-sims", "16",
              "--rollout", "knowledge", "--reuse-tree", "--episodes", "4", "--max-steps", "8",
              "--devices", "1", "--json", "--quiet", "--out", out], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout)
    assert res["settings"]["rollout"] == "knowledge" and res["episodes"] == 4
    assert res["settings"]["reuse_tree"] is True
    # The agent's model rules out moves off the grid and samples off a rock, so the
    # environment's -100 penalties for them never occur.
    assert min(e["return"] for e in batch.load_episodes(out / "episodes.jsonl")) > -100


@pytest.mark.slow
def test_exact_belief_plans_from_the_closed_form_belief(cache_dir):
    """``--belief exact``: PO-UCT on RockSample plans from :class:`RockBelief`
    (per-rock probabilities), with the knowledge model as the agent."""
    p = _run(["eval", "--env", "rocksample-4-2", "--solver", "pouct", "--belief", "exact",
              "--num-sims", "16", "--rollout", "knowledge", "--episodes", "4", "--max-steps", "8",
              "--devices", "1", "--json", "--quiet"], cache_dir)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout)
    assert res["belief"] == "exact" and res["episodes"] == 4
