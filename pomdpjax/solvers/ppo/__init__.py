"""Recurrent PPO: a GRU actor-critic trained on a ``vmap``-ed batch of environments
in one jitted loop (docs/ppo.md).

The whole training is one ``lax.scan`` over updates. An update is a ``lax.scan``
rollout of ``num_steps`` steps in ``num_envs`` environments, generalized advantage
estimation (:func:`gae`), then ``update_epochs`` passes over ``num_minibatches``
minibatches of whole environment sequences, each an optax step on the clipped
surrogate (:func:`ppo_loss`). The GRU's hidden state is reset at an episode's first
step, in the rollout and in the training pass (which replays each sequence from the
hidden state stored at the rollout's start).

The policy sees ``PrevActionObservation(FlattenObservation(env))``: the flattened
observation, the one-hot previous action and a first-step flag; it never sees a
belief. :func:`ppo_planner` turns trained parameters into a
:class:`pomdpjax.policies.Planner` (``pomdpjax.evaluate``, ``eval --solver ppo``).

Example::

    import jax, pomdpjax as pj
    from pomdpjax.solvers import ppo
    env = pj.rl.make("tiger")
    params, metrics = ppo.train(jax.random.key(0), env, ppo.PPOConfig(total_steps=200_000))
    res = pj.evaluate(jax.random.key(1), env.default_params, env.default_params,
                      pj.Histogram.from_model(env.default_params), ppo.ppo_planner(params),
                      num_episodes=1000, max_steps=100)
"""
from __future__ import annotations

from pomdpjax.solvers.ppo import nets
from pomdpjax.solvers.ppo.core import Batch, PPOConfig, gae, ppo_config, ppo_loss
from pomdpjax.solvers.ppo.planner import (check_params, load_params, null_observation,
                                          policy_features, ppo_planner, save_params)
from pomdpjax.solvers.ppo.loop import env_sizes, policy_env, train

__all__ = ["PPOConfig", "ppo_config", "gae", "ppo_loss", "Batch", "policy_env", "env_sizes",
           "train", "ppo_planner", "check_params", "policy_features", "null_observation",
           "save_params", "load_params", "nets"]
