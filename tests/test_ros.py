"""pomdpjax.ros: the control loop split into an agent and an environment node.

Without ROS: the host-stepped loop (:func:`pomdpjax.ros.loop.reference_episode`)
against the library's episode runner, the message codec, the environment node's
answering logic and the builders' errors.

With ROS (skipped with the reason where ``roscore`` or Debian's rospy is missing):
a real ``roscore`` on a free local port, the two nodes as subprocesses of the venv's
python, a 20-step Tiger episode with PO-UCT whose rewards, actions and beliefs equal
the in-process episode of the same key while one observation is dropped, malformed
observations, and bad parameters. Every wait is bounded (process timeouts, polls
by iteration); every process started is ended in the fixture's teardown.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import jax
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.ros import loop as rl
from pomdpjax.ros._node import DEBIAN_DIST_PACKAGES
from pomdpjax.ros.env_node import EnvServer
from pomdpjax.ros.messages import (MessageError, decode_action, decode_observation,
                                   encode_action, encode_observation)

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"num_sims": 100, "max_depth": 10}
SEED, EPISODE, STEPS, DROP = 3, 1, 20, 4


# ----------------------------------------------------------------------------- without ROS

@pytest.fixture(scope="module")
def tiger_loops():
    key = rl.episode_key(SEED, EPISODE)
    return rl.build_agent("tiger", "pouct", SETTINGS, key), rl.build_env("tiger", key)


@pytest.fixture(scope="module")
def reference(tiger_loops):
    """The host-stepped episode and the library's run_episode with the same key."""
    agent, env = tiger_loops
    ref = rl.reference_episode(agent, env, STEPS)
    key = jax.random.fold_in(jax.random.key(SEED), EPISODE)   # evaluate's episode EPISODE
    ep = pj.run_episode(key, env.model, agent.model, agent.belief0, agent.planner, STEPS)
    return ref, ep


def test_reference_episode_is_the_episode_runners(reference):
    ref, ep = reference
    assert ref["steps"] == int(ep.steps) == STEPS
    assert ref["rewards"] == np.asarray(ep.rewards).tolist()
    assert ref["actions"] == np.asarray(ep.actions).tolist()
    assert [int(o) for o in ref["observations"]] == np.asarray(ep.observations).tolist()
    assert set(ref["actions"]) >= {0} and len(set(ref["rewards"])) > 1   # listens and opens


def test_reference_beliefs_are_exact_bayes(reference):
    """Each belief summary against Bayes' rule on Tiger by hand (listen accuracy 0.85,
    a door opened resets the tiger uniformly)."""
    ref, _ = reference
    p_left = 0.5
    for a, o, b in zip(ref["actions"], ref["observations"], ref["beliefs"]):
        if a == 0:                              # listen: o = 0 hears left
            like = (0.85, 0.15) if int(o) == 0 else (0.15, 0.85)
            p_left = like[0] * p_left / (like[0] * p_left + like[1] * (1 - p_left))
        else:
            p_left = 0.5
        assert b["kind"] == "histogram"
        assert b["probability"] == pytest.approx(max(p_left, 1 - p_left), abs=1e-5)
        if abs(p_left - 0.5) > 1e-6:            # state 0: the tiger is behind the left door
            assert b["most_likely"] == (0 if p_left > 0.5 else 1)


def test_messages_round_trip_and_name_the_bad_field():
    struct = jax.ShapeDtypeStruct((), np.int32)
    spec = pj.make("tiger").observation_spec
    text = encode_observation(5, np.int32(1), -1.0, False)
    step, obs, r, done = decode_observation(text, struct, spec)
    assert (step, int(obs), r, done) == (5, 1, -1.0, False)
    assert decode_observation(encode_observation(2, None, 0.0, True), struct)[1] is None
    assert decode_action(encode_action(3, np.int32(2)), pj.make("tiger").action_spec)[0] == 3
    ok = {"step": 0, "observation": [1], "reward": -1.0, "done": False}
    bad = [("not json", ""), ("[1, 2]", ""), ({**ok, "step": -1}, "step"),
           ({**ok, "reward": "x"}, "reward"), ({**ok, "reward": float("nan")}, "reward"),
           ({**ok, "done": 1}, "done"), ({**ok, "observation": [0.5]}, "observation[0]"),
           ({**ok, "observation": [[1, 0]]}, "observation[0]"),
           ({**ok, "observation": [2]}, "observation[0]"),
           ({**ok, "observation": 1}, "observation"), ({**ok, "extra": 1}, "extra"),
           ({k: v for k, v in ok.items() if k != "reward"}, "reward")]
    for msg, field in bad:
        text = msg if isinstance(msg, str) else json.dumps(msg)
        with pytest.raises(MessageError) as e:
            decode_observation(text, struct, spec)
        assert e.value.field == field, (msg, str(e.value))
    for msg, field in [({"step": 0, "action": 3}, "action"), ({"step": 0, "action": 1.5}, "action"),
                       ({"step": "0", "action": 1}, "step"), ({"action": 1}, "step")]:
        with pytest.raises(MessageError) as e:
            decode_action(json.dumps(msg), pj.make("tiger").action_spec)
        assert e.value.field == field, (msg, str(e.value))


def test_env_server_steps_once_per_step(tiger_loops, reference):
    """Re-sent actions re-send the observation without stepping; other steps, other
    actions and malformed messages are refused; a dropped step's observation is
    published at the re-send. The observations are the in-process episode's."""
    _, env = tiger_loops
    ref, _ = reference
    sent, logs = [], []
    server = EnvServer(env, sent.append, lambda lvl, t: logs.append((lvl, t)), drop_steps=[1])
    act = lambda t: server.on_action(encode_action(t, ref["actions"][t]))   # noqa: E731
    act(0)
    act(0)
    assert len(sent) == 2 and sent[0] == sent[1] and server.next_step == 1
    act(1)                                        # dropped: computed, not published
    assert len(sent) == 2 and server.next_step == 2 and logs[-1][0] == "warn"
    act(1)
    assert len(sent) == 3 and server.next_step == 2
    server.on_action(encode_action(5, 0))
    server.on_action(encode_action(1, 1 - min(ref["actions"][1], 1)))
    server.on_action("{bad")
    assert len(sent) == 3 and [lvl for lvl, _ in logs[-3:]] == ["error"] * 3
    assert "out of order" in logs[-3][1] and "differs" in logs[-2][1] and "malformed" in logs[-1][1]
    for t in range(2, 4):
        act(t)
    struct = rl.observation_structure(env.model)
    got = [decode_observation(m, struct) for m in sent]
    steps = sorted({g[0] for g in got})
    assert steps == [0, 1, 2, 3]
    for g in got:
        assert int(g[1]) == int(ref["observations"][g[0]]) and g[2] == ref["rewards"][g[0]]


def test_terminal_states_end_the_episode_as_the_runner_ends_it():
    """RockSample(4, 2) driven east exits (a terminal state) after a few moves: the
    host-stepped episode stops there with the runner's steps and rewards, and the
    environment node answers the next step with a null observation."""
    from pomdpjax.envs.rocksample import EAST, RockBelief

    model = pj.make("rocksample-4-2")
    key = rl.episode_key(0)
    agent = rl.AgentLoop(key, model, RockBelief.from_model(model),
                         pj.fixed_sequence_policy([EAST]))
    env = rl.EnvLoop(key, model)
    ref = rl.reference_episode(agent, env, 10)
    ep = pj.run_episode(key, model, model, agent.belief0, agent.planner, 10)
    assert ref["terminated"] and bool(ep.terminated) and ref["steps"] == int(ep.steps) < 10
    assert ref["rewards"] == np.asarray(ep.rewards)[:ref["steps"]].tolist()
    assert ref["rewards"][-1] == 10.0                         # the exit's reward
    sent = []
    server = EnvServer(env, sent.append, lambda lvl, t: None)
    for t in range(ref["steps"] + 1):
        server.on_action(encode_action(t, EAST))
    struct = rl.observation_structure(model)
    got = [decode_observation(m, struct) for m in sent]
    assert [g[2] for g in got[:-1]] == ref["rewards"] and got[-2][3] is True
    assert got[-1][0] == ref["steps"] and got[-1][1] is None and got[-1][3] is True


def test_builders_name_what_is_wrong():
    key = rl.episode_key(0)
    cases = [(("nosuchenv", "pouct", {}), "env", "nosuchenv"),
             (("tiger", "nosuchsolver", {}), "solver", "nosuchsolver"),
             (("tiger", "pouct", {"num_simz": 3}), "settings", "num_simz"),
             (("tiger", "pouct", {"num_sims": -1}), "settings", "num_sims")]
    for args, what, name in cases:
        with pytest.raises(rl.SetupError) as e:
            rl.build_agent(*args, key)
        assert e.value.what == what and name in str(e.value), str(e.value)
    with pytest.raises(rl.SetupError, match="nosuchenv"):
        rl.build_env("nosuchenv", key)
    with pytest.raises(ValueError, match="episode"):
        rl.episode_key(0, -1)


# ----------------------------------------------------------------------------- with ROS

def _ros_missing() -> str | None:
    if shutil.which("roscore") is None:
        return "roscore is not installed (Debian: apt-get install ros-core; `make install` does)"
    try:
        import rospy  # noqa: F401
    except ImportError:
        if not os.path.isdir(os.path.join(DEBIAN_DIST_PACKAGES, "rospy")):
            return "rospy is not installed (Debian: apt-get install python3-rospy)"
    return None


needs_ros = pytest.mark.skipif(_ros_missing() is not None, reason=str(_ros_missing()))


class Ros:
    """A roscore on a free port, and the processes the tests start against it."""

    def __init__(self, tmp: Path):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.tmp, self.procs = tmp, []
        self.env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{self.port}",
                    "ROS_IP": "127.0.0.1", "ROS_HOME": str(tmp / "ros_home"),
                    "ROS_LOG_DIR": str(tmp / "ros_log"), "PYTHONUNBUFFERED": "1",
                    "XLA_FLAGS": os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")}

    def start(self, name: str, args: list[str]) -> tuple[subprocess.Popen, Path]:
        log = self.tmp / f"{name}.log"
        with open(log, "w") as f:
            p = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=self.env,
                                 cwd=ROOT, start_new_session=True)
        self.procs.append(p)
        return p, log

    def node(self, module: str, name: str, **params) -> tuple[subprocess.Popen, Path]:
        args = [sys.executable, "-m", f"pomdpjax.ros.{module}", f"__name:={name}"]
        args += [f"_{k}:={v if isinstance(v, str) else json.dumps(v)}" for k, v in params.items()]
        return self.start(name, args)

    def wait_for_master(self) -> None:
        master = xmlrpc.client.ServerProxy(self.env["ROS_MASTER_URI"])
        for _ in range(300):                         # 300 polls of 0.1 s at most
            try:
                master.getSystemState("/test_ros")
                return
            except OSError:
                time.sleep(0.1)
        pytest.fail(f"roscore did not answer on port {self.port}:\n"
                    + (self.tmp / "roscore.log").read_text())

    def wait_for_publishers(self, topic: str, count: int) -> None:
        master = xmlrpc.client.ServerProxy(self.env["ROS_MASTER_URI"])
        for _ in range(600):                         # 600 polls of 0.1 s at most
            pubs = dict((t, n) for t, n in master.getSystemState("/test_ros")[2][0])
            if len(pubs.get(topic, [])) >= count:
                return
            time.sleep(0.1)
        pytest.fail(f"fewer than {count} publishers on {topic}")

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                _signal_group(p, signal.SIGINT)
        for p in reversed(self.procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait(timeout=10)


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    """``sig`` to the process group of ``p`` (a session the test started)."""
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    r = Ros(tmp_path_factory.mktemp("ros"))
    try:
        r.start("roscore", ["roscore", "-p", str(r.port)])
        r.wait_for_master()
        yield r
    finally:
        r.stop_all()


def _wait(p: subprocess.Popen, log: Path, timeout: float = 150) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{log.name} still running after {timeout} s:\n{log.read_text()[-3000:]}")


@needs_ros
def test_ros_episode_equals_in_process_with_a_dropped_observation(ros, reference, tmp_path):
    ref, ep = reference          # computed first: the nodes load its compiled programs
    topics = {"action_topic": "/t1/action", "observation_topic": "/t1/observation"}
    common = {"seed": SEED, "episode": EPISODE, **topics}
    env, env_log = ros.node("env_node", "t1_env", env="tiger", drop_steps=[DROP], **common)
    result = tmp_path / "t1.json"
    agent, log = ros.node("agent_node", "t1_agent", env="tiger", solver="pouct",
                          settings=SETTINGS, max_steps=STEPS, obs_timeout=1.5, max_retries=2,
                          connect_timeout=60.0,
                          belief_topic="/t1/belief", result_path=str(result), **common)
    rc = _wait(agent, log)
    text = log.read_text()
    assert rc == 0, text[-3000:]
    rec = json.loads(result.read_text())
    assert rec["status"] == "done" and rec["steps"] == STEPS
    assert rec["rewards"] == np.asarray(ep.rewards).tolist() == ref["rewards"]
    assert rec["actions"] == np.asarray(ep.actions).tolist()
    assert rec["observations"] == [[o] for o in np.asarray(ep.observations).tolist()]
    assert rec["beliefs"] == ref["beliefs"]                   # the belief was not corrupted
    assert f"no observation for step {DROP} on /t1/observation within 1.5 s (try 1 of 3)" in text
    assert f"step {DROP}: published action {ref['actions'][DROP]} on /t1/action " \
           f"(re-publication 1 of 2)" in text
    env_text = env_log.read_text()
    assert f"dropping the observation of step {DROP}" in env_text
    assert f"action for step {DROP} again: re-sending its observation" in env_text
    assert env.poll() is None                                 # the environment keeps serving
    os.killpg(env.pid, signal.SIGINT)                         # ... until ROS shuts it down
    assert _wait(env, env_log, timeout=60) == 0, env_log.read_text()[-3000:]
    # the node's python: the venv's numpy and jax, rospy wherever it was found
    line = next(x for x in text.splitlines() if "modules: numpy " in x)
    assert f"numpy {np.__file__}," in line and f"jax {jax.__file__}," in line
    assert np.__file__.startswith(sys.prefix) and "rospy/__init__.py" in line


@needs_ros
def test_ros_malformed_observations_are_logged_and_ignored(ros, tmp_path):
    """Latched publishers of malformed observations (and of one for another step)
    are connected first: the agent logs each and ignores it, keeps waiting, re-publishes
    its action once, then stops with status 1 and an untouched belief."""
    if shutil.which("rostopic") is None:
        pytest.skip("rostopic is not installed (Debian: python3-rostopic, part of ros-core)")
    ok = {"step": 0, "observation": [1], "reward": -1.0, "done": False}
    msgs = ["not json", json.dumps({**ok, "observation": [0.5]}),
            json.dumps({**ok, "reward": None}), json.dumps({**ok, "step": 7})]
    for i, m in enumerate(msgs):          # latched: each stays for subscribers to come
        ros.start(f"t2_pub{i}", ["rostopic", "pub", "/t2/observation", "std_msgs/String",
                                 f"data: '{m}'"])
    ros.wait_for_publishers("/t2/observation", len(msgs))
    stopped = tmp_path / "t2_stop.json"                       # an agent that ROS shuts down
    stop, stop_log = ros.node("agent_node", "t2_stop", env="tiger", solver="random",
                              obs_timeout=60.0, connect_timeout=0.1, result_path=str(stopped),
                              action_topic="/t2s/action", observation_topic="/t2s/observation",
                              belief_topic="/t2s/belief")
    result = tmp_path / "t2.json"
    agent, log = ros.node("agent_node", "t2_agent", env="tiger", solver="random",
                          max_steps=5, obs_timeout=3.0, max_retries=1, connect_timeout=0.1,
                          result_path=str(result), action_topic="/t2/action",
                          observation_topic="/t2/observation", belief_topic="/t2/belief")
    rc = _wait(agent, log)
    text = log.read_text()
    assert rc == 1, text[-3000:]
    assert "malformed observation message on /t2/observation: not valid JSON" in text
    assert "malformed observation message on /t2/observation: field 'observation[0]'" in text
    assert "malformed observation message on /t2/observation: field 'reward'" in text
    assert "observation of step 7 ignored: waiting for step 0" in text
    assert "(re-publication 1 of 1)" in text                  # it kept running
    assert "no observation for step 0 after 2 publications" in text
    rec = json.loads(result.read_text())
    assert rec["status"] == "no_observation" and rec["steps"] == 0 and rec["beliefs"] == []
    for _ in range(1500):                                     # 0.1 s polls, bounded
        if "step 0: published action" in stop_log.read_text() or stop.poll() is not None:
            break
        time.sleep(0.1)
    os.killpg(stop.pid, signal.SIGINT)                        # a shutdown request while waiting
    assert _wait(stop, stop_log, timeout=60) == 0, stop_log.read_text()[-3000:]
    assert json.loads(stopped.read_text())["status"] == "shutdown"


@needs_ros
def test_ros_bad_parameters_exit_2_naming_the_parameter(ros):
    cases = [("agent_node", {"env": "nosuchenv"},
              "parameter ~env: unknown environment 'nosuchenv'"),
             ("agent_node", {"solver": "pomcp"},       # fails while tracing: a Histogram
              "parameter ~solver: pomcp cannot run on tiger: POMCP needs"),
             ("env_node", {"env": "nosuchenv"}, "parameter ~env: unknown environment")]
    procs = [ros.node(module, f"t3_bad{i}", **params) + (want,)
             for i, (module, params, want) in enumerate(cases)]
    for p, log, want in procs:
        rc = _wait(p, log, timeout=120)
        text = log.read_text()
        assert rc == 2 and want in text and "[FATAL]" in text, text[-2000:]
        assert "published" not in text


class _FakeRospy:
    """The three calls read_params makes, over a dict of private parameters."""

    def __init__(self, params: dict):
        self.params = {f"/node/{k}": v for k, v in params.items()}

    def get_name(self):
        return "/node"

    def get_param_names(self):
        return list(self.params) + ["/rosdistro"]

    def get_param(self, name, default):
        return self.params.get("/node/" + name.lstrip("~"), default)


def test_read_params_defaults_checks_and_misspelt_names():
    from pomdpjax.ros import agent_node, env_node
    from pomdpjax.ros._node import ParamError, read_params

    p = read_params(_FakeRospy({"env": "tiger", "obs_timeout": 2}), agent_node.PARAMS)
    assert p["env"] == "tiger" and p["obs_timeout"] == 2.0 and p["max_steps"] == 100
    assert read_params(_FakeRospy({"drop_steps": [1, 4]}), env_node.PARAMS)["drop_steps"] == [1, 4]
    bad = [({"obs_timout": 1.0}, "~obs_timout: unknown"), ({"max_steps": -1}, "~max_steps"),
           ({"max_steps": True}, "~max_steps"), ({"obs_timeout": 0}, "~obs_timeout"),
           ({"settings": "num_sims=3"}, "~settings"), ({"seed": 1.5}, "~seed"),
           ({"action_topic": "a b"}, "~action_topic"), ({"env": 3}, "~env")]
    for params, want in bad:
        with pytest.raises(ParamError, match=want):
            read_params(_FakeRospy(params), agent_node.PARAMS)
    with pytest.raises(ParamError, match="~drop_steps"):
        read_params(_FakeRospy({"drop_steps": [-1]}), env_node.PARAMS)
