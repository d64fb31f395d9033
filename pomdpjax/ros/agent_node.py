"""The agent node: ``python -m pomdpjax.ros.agent_node [_param:=value ...]``.

It holds an agent (model, belief, planner) built from the registry, and runs one
episode: plan, publish the action, wait for the observation, update the belief,
publish the belief summary, until a terminal state, ``~max_steps`` steps or a ROS
shutdown (Ctrl-C, ``rosnode kill``). Messages and parameters: ``docs/ros.md``.

Exit status: 0 when the episode ended or ROS shut down, 1 when no observation came
after ``~max_retries`` re-publications of an action, 2 for a bad parameter (logged,
naming it; nothing is published).
"""
from __future__ import annotations

import json
import queue
import sys
import time
from typing import Any

from pomdpjax.ros import _node
from pomdpjax.ros._node import Param

__all__ = ["PARAMS", "main", "run"]

#: The node's private parameters.
PARAMS = (
    Param("env", "tiger", _node.text, "registry name of the environment"),
    Param("solver", "pouct", _node.text, "registry name of the solver"),
    Param("settings", {}, _node.mapping, "the solver's settings (``eval --list``)"),
    Param("seed", 0, _node.integer, "base seed"),
    Param("episode", 0, _node.non_negative_int, "episode index: key fold_in(key(seed), episode)"),
    Param("max_steps", 100, _node.positive_int, "steps at most"),
    Param("obs_timeout", 5.0, _node.positive_float, "seconds to wait for an observation"),
    Param("max_retries", 3, _node.non_negative_int, "re-publications of an unanswered action"),
    Param("connect_timeout", 5.0, _node.positive_float,
          "seconds to wait for a subscriber to the actions before the first one"),
    Param("action_topic", "/pomdpjax/action", _node.topic, "where actions go"),
    Param("observation_topic", "/pomdpjax/observation", _node.topic, "where observations come"),
    Param("belief_topic", "/pomdpjax/belief", _node.topic, "where belief summaries go"),
    Param("result_path", "", _node.text, "JSON file for the episode's record ('': none)"),
)


class _Inbox:
    """Observation messages, decoded and checked in the subscriber's thread."""

    def __init__(self, rospy: Any, topic: str, structure: Any, spec: Any):
        from pomdpjax.ros.messages import MessageError, decode_observation

        self.rospy, self.topic, self.queue = rospy, topic, queue.Queue()
        self._decode = lambda text: decode_observation(text, structure, spec)
        self._error = MessageError

    def callback(self, msg: Any) -> None:
        try:
            item = self._decode(msg.data)
        except self._error as e:
            self.rospy.logerr(f"malformed observation message on {self.topic}: {e}; ignored")
            return
        self.queue.put(item)

    def wait(self, step: int, timeout: float) -> tuple | None:
        """The observation of ``step``, or ``None`` after ``timeout`` seconds or at
        shutdown; observations of other steps are logged and dropped."""
        deadline = time.monotonic() + timeout
        while not self.rospy.is_shutdown():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                item = self.queue.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if item[0] == step:
                return item
            self.rospy.logwarn(f"observation of step {item[0]} ignored: waiting for step {step}")
        return None


def _exchange(rospy: Any, String: Any, pub: Any, inbox: _Inbox, p: dict, t: int,
              action: Any) -> tuple | None:
    """Publish the action of step ``t`` and wait for its observation, re-publishing
    it up to ``~max_retries`` times; ``None`` when none came (or at shutdown)."""
    from pomdpjax.ros.messages import encode_action

    text = encode_action(t, action)
    shown = json.loads(text)["action"]
    for attempt in range(p["max_retries"] + 1):
        pub.publish(String(text))
        rospy.loginfo(f"step {t}: published action {shown} on {p['action_topic']}"
                      + (f" (re-publication {attempt} of {p['max_retries']})" if attempt else ""))
        item = inbox.wait(t, p["obs_timeout"])
        if item is not None or rospy.is_shutdown():
            return item
        rospy.logwarn(f"no observation for step {t} on {p['observation_topic']} within "
                      f"{p['obs_timeout']} s (try {attempt + 1} of {p['max_retries'] + 1}); "
                      "the belief is not updated")
    rospy.logerr(f"no observation for step {t} after {p['max_retries'] + 1} publications of "
                 f"action {shown}: stopping; the belief holds the observations of steps 0..{t - 1}")
    return None


def _wait_for_subscriber(rospy: Any, pub: Any, timeout: float) -> None:
    for _ in range(max(1, int(timeout / 0.05))):
        if pub.get_num_connections() > 0 or rospy.is_shutdown():
            return
        time.sleep(0.05)
    rospy.logwarn("no subscriber on the action topic yet: publishing anyway")


def run(rospy: Any, String: Any, p: dict, agent: Any, s: Any) -> tuple[int, dict]:
    """The episode loop of a started node, from the agent's state ``s``;
    ``(exit status, record)``.

    The record has ``actions``, ``rewards``, ``observations`` (leaf lists),
    ``beliefs`` (summaries after each update), ``steps``, ``return``,
    ``terminated`` and ``status`` (``"done"``, ``"no_observation"`` or ``"shutdown"``).
    """
    import jax
    import numpy as np

    from pomdpjax.models.specs import get_observation_spec
    from pomdpjax.ros.loop import belief_summary, observation_structure
    from pomdpjax.ros.messages import encode_belief

    inbox = _Inbox(rospy, p["observation_topic"], observation_structure(agent.model),
                   get_observation_spec(agent.model))
    pub = rospy.Publisher(p["action_topic"], String, queue_size=10)
    belief_pub = rospy.Publisher(p["belief_topic"], String, queue_size=10, latch=True)
    rospy.Subscriber(p["observation_topic"], String, inbox.callback, queue_size=100)
    _wait_for_subscriber(rospy, pub, p["connect_timeout"])
    rec = {"actions": [], "rewards": [], "observations": [], "beliefs": [], "steps": 0,
           "return": 0.0, "terminated": False, "status": "done"}
    for t in range(p["max_steps"]):
        if rospy.is_shutdown():
            rec["status"] = "shutdown"
            break
        a, s_planned, _, _ = agent.plan(t, s)
        item = _exchange(rospy, String, pub, inbox, p, t, a)
        if item is None:
            rec["status"] = "shutdown" if rospy.is_shutdown() else "no_observation"
            break
        _, obs, r, done = item
        if obs is None:            # the environment was terminal already: it did not step
            rec["terminated"] = True
            break
        s = agent.update(t, s_planned, a, obs)
        summary = belief_summary(s.belief)
        rec["actions"].append(np.asarray(a).tolist())
        rec["rewards"].append(r)
        rec["observations"].append([np.asarray(x).tolist()
                                    for x in jax.tree_util.tree_leaves(obs)])
        rec["beliefs"].append(summary)
        rec["steps"], rec["return"] = t + 1, rec["return"] + r
        belief_pub.publish(String(encode_belief(t, a, r, rec["return"], summary)))
        rospy.loginfo(f"step {t}: reward {r}, belief {json.dumps(summary)}")
        if done:
            rec["terminated"] = True
            break
    code = _node.EXIT_NO_OBSERVATION if rec["status"] == "no_observation" else _node.EXIT_OK
    return code, rec


def main(argv: list[str] | None = None) -> int:
    """Start the node, run one episode; returns the exit status."""
    rospy, String = _node.import_rospy()
    rospy.init_node("pomdpjax_agent", argv=argv)
    from pomdpjax.ros.loop import SetupError, build_agent, episode_key

    try:
        p = _node.read_params(rospy, PARAMS)
        _node.prepare_process()
        agent = build_agent(p["env"], p["solver"], p["settings"],
                            episode_key(p["seed"], p["episode"]))
        s0 = agent.start()
        agent.warm_up(s0)          # compiled before anything is published
    except _node.ParamError as e:
        rospy.logfatal(str(e))
        return _node.EXIT_BAD_PARAMS
    except SetupError as e:
        rospy.logfatal(f"parameter ~{e.what}: {e}")
        return _node.EXIT_BAD_PARAMS
    except (TypeError, ValueError, NotImplementedError) as e:   # raised while tracing
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        rospy.logfatal(f"parameter ~solver: {p['solver']} cannot run on {p['env']}: {first}")
        return _node.EXIT_BAD_PARAMS
    rospy.loginfo(f"agent ready: env {p['env']}, solver {p['solver']}, settings "
                  f"{p['settings']}, seed {p['seed']}, episode {p['episode']}")
    rospy.loginfo(_node.module_paths(rospy))
    code, rec = run(rospy, String, p, agent, s0)
    rospy.loginfo(f"episode {rec['status']}: {rec['steps']} steps, return {rec['return']}, "
                  f"terminated {rec['terminated']}")
    if p["result_path"]:
        keep = {k: p[k] for k in ("env", "solver", "settings", "seed", "episode")}
        with open(p["result_path"], "w", encoding="utf-8") as f:
            json.dump({**keep, **rec}, f)
    rospy.signal_shutdown("episode over")
    return code


if __name__ == "__main__":
    sys.exit(main())
