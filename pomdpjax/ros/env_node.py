"""The simulated environment node: ``python -m pomdpjax.ros.env_node [_param:=value ...]``.

It holds a registry environment and its true state. Each action message of the
next step advances the state (the episode runner's environment step, with its key)
and publishes the observation, reward and terminal flag. An action for the step it
has just answered is a re-publication (the agent saw no observation): it re-sends
that observation without stepping again, so a lost message never advances the
world twice. Any other step is logged and ignored, as is a malformed message. Once
the state is terminal, the next step's action is answered with ``"observation":
null``. It runs until ROS shuts down. Messages and parameters: ``docs/ros.md``.

Exit status: 0 at shutdown, 2 for a bad parameter (logged, naming it).
"""
from __future__ import annotations

import sys
import threading
from typing import Any

import numpy as np

from pomdpjax.ros import _node
from pomdpjax.ros._node import Param

__all__ = ["PARAMS", "EnvServer", "main"]

#: The node's private parameters.
PARAMS = (
    Param("env", "tiger", _node.text, "registry name of the environment"),
    Param("seed", 0, _node.integer, "base seed (the agent's)"),
    Param("episode", 0, _node.non_negative_int, "episode index (the agent's)"),
    Param("action_topic", "/pomdpjax/action", _node.topic, "where actions come"),
    Param("observation_topic", "/pomdpjax/observation", _node.topic, "where observations go"),
    Param("drop_steps", [], _node.int_list,
          "steps whose first observation is not published (fault injection)"),
)


class EnvServer:
    """The environment's side of the loop, answering action messages (thread-safe).

    Args:
      loop: a :class:`pomdpjax.ros.loop.EnvLoop`.
      publish: called with each observation message's JSON text.
      log: ``(level, text)`` with level ``"info"``, ``"warn"`` or ``"error"``.
      drop_steps: steps whose first observation is computed but not published.
    """

    def __init__(self, loop: Any, publish: Any, log: Any, drop_steps: list[int] = ()):
        self.loop, self.publish, self.log = loop, publish, log
        self.state = loop.start()
        self.next_step = 0
        self.last: tuple[int, Any, str] | None = None   # (step, action, message)
        self.drops = set(drop_steps)
        self.lock = threading.Lock()

    def on_action(self, text: str) -> None:
        """Answer one action message."""
        from pomdpjax.ros.messages import MessageError, decode_action, encode_observation

        try:
            t, action = decode_action(text, self.loop.action_spec)
        except MessageError as e:
            self.log("error", f"malformed action message: {e}; ignored")
            return
        with self.lock:
            if self.last is not None and t == self.last[0]:
                if not np.array_equal(action, self.last[1]):
                    self.log("error", f"action {action.tolist()} for step {t} differs from the "
                                      f"one executed ({self.last[1].tolist()}); ignored")
                    return
                self.log("warn", f"action for step {t} again: re-sending its observation")
                self.publish(self.last[2])
                return
            if t != self.next_step:
                self.log("error", f"action for step {t} out of order: expected step "
                                  f"{self.next_step}; ignored")
                return
            if self.state.done:
                msg = encode_observation(t, None, 0.0, True)
                self.log("info", f"step {t}: already terminal, not stepping")
            else:
                self.state, obs, r = self.loop.step(t, self.state, action)
                msg = encode_observation(t, obs, r, self.state.done)
                self.next_step += 1
                self.log("info", f"step {t}: action {action.tolist()} -> {msg}")
            self.last = (t, action, msg)
            if t in self.drops:
                self.drops.discard(t)
                self.log("warn", f"dropping the observation of step {t} (~drop_steps)")
                return
            self.publish(msg)


def main(argv: list[str] | None = None) -> int:
    """Start the node and serve until shutdown; returns the exit status."""
    rospy, String = _node.import_rospy()
    rospy.init_node("pomdpjax_env", argv=argv)
    from pomdpjax.ros.loop import SetupError, build_env, episode_key

    try:
        p = _node.read_params(rospy, PARAMS)
        _node.prepare_process()
        loop = build_env(p["env"], episode_key(p["seed"], p["episode"]))
    except _node.ParamError as e:
        rospy.logfatal(str(e))
        return _node.EXIT_BAD_PARAMS
    except SetupError as e:
        rospy.logfatal(f"parameter ~{e.what}: {e}")
        return _node.EXIT_BAD_PARAMS
    pub = rospy.Publisher(p["observation_topic"], String, queue_size=10)
    logs = {"info": rospy.loginfo, "warn": rospy.logwarn, "error": rospy.logerr}
    server = EnvServer(loop, lambda text: pub.publish(String(text)),
                       lambda level, text: logs[level](text), p["drop_steps"])
    loop.warm_up(server.state)
    rospy.Subscriber(p["action_topic"], String, lambda m: server.on_action(m.data),
                     queue_size=100)
    rospy.loginfo(f"environment ready: env {p['env']}, seed {p['seed']}, episode "
                  f"{p['episode']}; actions on {p['action_topic']}, observations on "
                  f"{p['observation_topic']}")
    rospy.spin()
    return _node.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
