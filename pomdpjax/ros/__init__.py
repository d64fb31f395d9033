"""The POMDP control loop as ROS 1 nodes (an optional extra: nothing else in
pomdpjax imports this package, and only the node modules import rospy).

* :mod:`pomdpjax.ros.agent_node`: ``python -m pomdpjax.ros.agent_node``, an agent
  (model, belief, planner from the registries) that publishes actions, waits for
  observations, updates its belief and publishes its summary;
* :mod:`pomdpjax.ros.env_node`: ``python -m pomdpjax.ros.env_node``, a simulated
  environment for any registered model;
* :mod:`pomdpjax.ros.loop`: the two halves of the control loop stepped from the host
  with the episode runner's key schedule (no ROS), and :func:`~pomdpjax.ros.loop.reference_episode`,
  the same episode in one process;
* :mod:`pomdpjax.ros.messages`: the JSON payloads (``std_msgs/String``).

See ``docs/ros.md``.
"""
from pomdpjax.ros.loop import (AgentLoop, AgentState, EnvLoop, EnvState, EpisodeKeys,
                               SetupError, belief_summary, build_agent, build_env, episode_key,
                               observation_structure, reference_episode, split_keys)
from pomdpjax.ros.messages import (MessageError, decode_action, decode_observation,
                                   encode_action, encode_belief, encode_observation)

__all__ = ["AgentLoop", "AgentState", "EnvLoop", "EnvState", "EpisodeKeys", "SetupError",
           "belief_summary", "build_agent", "build_env", "episode_key", "observation_structure",
           "reference_episode", "split_keys", "MessageError", "decode_action",
           "decode_observation", "encode_action", "encode_belief", "encode_observation"]
