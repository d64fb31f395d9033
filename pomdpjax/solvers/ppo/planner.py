"""A trained PPO network as a :class:`pomdpjax.policies.Planner`, and its file format."""
from __future__ import annotations

import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.policies import Planner
from pomdpjax.solvers.ppo import nets

__all__ = ["ppo_planner", "check_params", "policy_features", "null_observation", "save_params",
           "load_params"]

_FORMAT = "pomdpjax-ppo-1"


def _spaces(model: Any) -> tuple[Any, Any]:
    from pomdpjax import rl

    env = rl.GymEnv(model)
    return env.observation_space(), env.action_space()


def policy_features(model: Any, observation: Any, prev_action: jax.Array, first: jax.Array
                    ) -> jax.Array:
    """float32[D]: the policy's input as ``PrevActionObservation(FlattenObservation(
    GymEnv(model)))`` emits it: the flattened observation (``Discrete`` one-hot), the
    one-hot previous action (zeros at an episode's first step) and the first-step flag.

    Args:
      model: the pomdpjax model (its observation and action spaces).
      observation: one of the model's observations (the null observation at the
        first step: :func:`null_observation`).
      prev_action: int32[] the previous action (ignored when ``first``).
      first: bool[] this is the episode's first step.
    """
    obs_space, act_space = _spaces(model)
    first = jnp.asarray(first, bool)
    prev = jnp.where(first, 0.0, act_space.flatten(jnp.asarray(prev_action, jnp.int32)))
    return jnp.concatenate([obs_space.flatten(observation), prev,
                            first.astype(jnp.float32)[None]]).astype(jnp.float32)


def null_observation(model: Any) -> Any:
    """The observation a ``GymEnv`` resets to (zeros of the observation space)."""
    return _spaces(model)[0].zeros()


def check_params(params: nets.Params, model: Any) -> None:
    """``ValueError`` unless ``params`` take this model's policy input and actions."""
    d = int(params["embed"]["w"].shape[0])
    a = int(params["actor"]["w2"].shape[1])
    if a != model.num_actions:
        raise ValueError(f"the PPO params have {a} actions but the model has "
                         f"{model.num_actions}: params trained on another environment")
    x = jax.eval_shape(lambda: policy_features(model, null_observation(model), jnp.int32(0),
                                               jnp.bool_(True)))
    if x.shape != (d,):
        raise ValueError(f"the PPO params take {d} input features but this model's policy "
                         f"input has {x.shape[0]}: params trained on another environment")


def ppo_planner(params: nets.Params, greedy: bool = True, name: str = "ppo") -> Planner:
    """The trained policy as a Planner; it ignores the belief (kept unchanged).

    The planner state is ``{"h": float32[H], "obs": the last observation,
    "prev_action": int32[], "first": bool[]}``; ``plan`` runs one GRU step on
    :func:`policy_features` of it and picks the most likely action (``greedy``) or
    samples the policy. ``info`` holds the critic's ``value``.
    """
    def init(key, model, belief):
        del key, belief
        check_params(params, model)
        return {"h": nets.initial_hidden(params), "obs": null_observation(model),
                "prev_action": jnp.int32(0), "first": jnp.bool_(True)}

    def plan(key, model, belief, state):
        x = policy_features(model, state["obs"], state["prev_action"], state["first"])
        h, logits, value = nets.step(params, state["h"], x, jnp.bool_(False))
        action = jnp.argmax(logits) if greedy else jax.random.categorical(key, logits)
        return action.astype(jnp.int32), {**state, "h": h}, {"value": value}

    def update(key, model, belief, state, action, observation):
        return belief, {**state, "obs": observation, "prev_action": jnp.asarray(action, jnp.int32),
                        "first": jnp.bool_(False)}

    return Planner(init, plan, update, name=name)


def save_params(path: str | os.PathLike, params: nets.Params, meta: dict | None = None) -> None:
    """Write ``params`` (and a JSON-able ``meta`` dict) to an ``.npz`` file."""
    arrays = {f"{g}/{k}": np.asarray(v) for g, d in params.items() for k, v in d.items()}
    info = {"format": _FORMAT, "meta": meta or {}}
    with open(path, "wb") as f:
        np.savez(f, __info__=np.frombuffer(json.dumps(info).encode(), np.uint8), **arrays)


def load_params(path: str | os.PathLike) -> tuple[nets.Params, dict]:
    """``(params, meta)`` from a file :func:`save_params` wrote; ``ValueError`` when
    ``path`` is not one."""
    try:
        data = np.load(path, allow_pickle=False)
        info = json.loads(bytes(data["__info__"]).decode())
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"params file {str(path)!r} is not a PPO params file: {e}") from None
    if info.get("format") != _FORMAT:
        raise ValueError(f"params file {str(path)!r} has format {info.get('format')!r}, "
                         f"expected {_FORMAT!r}")
    params: dict = {}
    for k in data.files:
        if k != "__info__":
            g, n = k.split("/")
            params.setdefault(g, {})[n] = jnp.asarray(data[k])
    expected = {g: set(d) for g, d in nets.init(jax.random.key(0), 1, 1, 1).items()}
    if {g: set(d) for g, d in params.items()} != expected:
        raise ValueError(f"params file {str(path)!r} does not hold the PPO network's arrays")
    return params, info["meta"]
