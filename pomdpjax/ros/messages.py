"""The JSON payloads the nodes exchange, each in the ``data`` field of a ``std_msgs/String``.

Action (agent -> environment)::

    {"step": 3, "action": 1}

``action`` is an integer for a ``Discrete`` action spec, a (nested) list of numbers
of the spec's shape for a ``Box`` one.

Observation (environment -> agent)::

    {"step": 3, "observation": [2], "reward": -1.0, "done": false}

``observation`` is the list of the observation pytree's leaves, in the order of
``jax.tree_util.tree_leaves`` (one leaf for most models: ``[2]`` is Tiger's
observation 2), each a number or a nested list of its shape; ``null`` when the
environment was already in a terminal state and did not step. ``reward`` is the
step's reward, ``done`` whether the new state is terminal.

Belief (agent, after each update)::

    {"step": 3, "action": 1, "reward": -1.0, "return": -4.0,
     "belief": {"kind": "histogram", "most_likely": 0, "probability": 0.97}}

(see :func:`pomdpjax.ros.loop.belief_summary` for the ``belief`` field).

Decoding checks every field and raises :class:`MessageError` naming the field and
what was expected.
"""
from __future__ import annotations

import json
import math
from typing import Any

import jax
import numpy as np

__all__ = ["MessageError", "encode_action", "decode_action", "encode_observation",
           "decode_observation", "encode_belief"]


class MessageError(ValueError):
    """A malformed message; ``field`` names the offending field (``""``: the whole message)."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"field {field!r}: {message}" if field else message)


def _load(text: Any, keys: tuple[str, ...]) -> dict:
    if not isinstance(text, str):
        raise MessageError("", f"expected a JSON string, got {type(text).__name__}")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise MessageError("", f"not valid JSON ({e.msg} at position {e.pos}): {text[:80]!r}")
    if not isinstance(obj, dict):
        raise MessageError("", f"expected a JSON object, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise MessageError(missing[0], f"missing (a message has the fields {', '.join(keys)})")
    extra = sorted(set(obj) - set(keys))
    if extra:
        raise MessageError(extra[0], f"unknown field (a message has the fields {', '.join(keys)})")
    return obj


def _step(obj: dict) -> int:
    v = obj["step"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise MessageError("step", f"expected an integer >= 0, got {v!r}")
    return v


def _array(value: Any, shape: tuple, dtype: Any, field: str) -> np.ndarray:
    """``value`` (a number or nested list) as an array of ``shape`` and ``dtype``;
    an integer or boolean dtype takes only integers or booleans, a float one any number."""
    dtype = np.dtype(dtype)
    try:
        a = np.asarray(value)
    except (ValueError, TypeError):
        raise MessageError(field, f"expected a number or a nested list of shape {shape}")
    if a.dtype == object or a.dtype.kind not in "biuf":
        raise MessageError(field, f"expected numbers of shape {shape} ({dtype}), got {value!r}")
    if tuple(a.shape) != tuple(shape):
        raise MessageError(field, f"expected shape {tuple(shape)} ({dtype}), got shape "
                                  f"{tuple(a.shape)}")
    if dtype.kind == "b":
        if a.dtype.kind != "b":
            raise MessageError(field, f"expected booleans ({dtype}), got {value!r}")
    elif dtype.kind in "iu":
        if a.dtype.kind not in "biu":
            raise MessageError(field, f"expected integers ({dtype}), got {value!r}")
        info = np.iinfo(dtype)
        if a.size and (a.min() < info.min or a.max() > info.max):
            raise MessageError(field, f"value out of the range of {dtype}: {value!r}")
    elif a.size and not np.all(np.isfinite(a.astype(np.float64))):
        raise MessageError(field, f"expected finite numbers, got {value!r}")
    return a.astype(dtype)


def encode_action(step: int, action: Any) -> str:
    """The action message of ``step`` (``action``: an integer, or an array for a ``Box`` spec)."""
    return json.dumps({"step": int(step), "action": np.asarray(action).tolist()})


def decode_action(text: str, spec: Any) -> tuple[int, np.ndarray]:
    """``(step, action)`` from an action message, checked against the environment's
    action spec (``Discrete``: an integer in ``[0, n)``; ``Box``: numbers of its
    shape within its bounds; ``None``: an integer).

    Raises:
      MessageError: naming the malformed field.
    """
    from pomdpjax.models.specs import Discrete

    obj = _load(text, ("step", "action"))
    step = _step(obj)
    if spec is None or isinstance(spec, Discrete):
        a = _array(obj["action"], (), np.int32, "action")
        if spec is not None and not 0 <= int(a) < spec.n:
            raise MessageError("action", f"expected an integer in [0, {spec.n}), got {int(a)}")
        return step, a
    a = _array(obj["action"], tuple(spec.shape), spec.dtype, "action")
    if np.any(a < spec.low_array) or np.any(a > spec.high_array):
        raise MessageError("action", f"outside the action space {spec}: {obj['action']!r}")
    return step, a


def encode_observation(step: int, observation: Any, reward: float, done: bool) -> str:
    """The observation message of ``step``; ``observation=None`` for an environment
    that was already terminal."""
    leaves = (None if observation is None else
              [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(observation)])
    return json.dumps({"step": int(step), "observation": leaves, "reward": float(reward),
                       "done": bool(done)})


def decode_observation(text: str, structure: Any, spec: Any = None
                       ) -> tuple[int, Any, float, bool]:
    """``(step, observation pytree or None, reward, done)`` from an observation message.

    Args:
      text: the message's JSON.
      structure: the observation pytree with ``jax.ShapeDtypeStruct`` leaves
        (:func:`pomdpjax.ros.loop.observation_structure`); each leaf of the message
        must have its shape and a compatible dtype.
      spec: the model's observation spec; a ``Discrete(n)`` one also requires the
        observation to lie in ``[0, n)``.

    Raises:
      MessageError: naming the malformed field (``observation[i]`` for leaf ``i``).
    """
    obj = _load(text, ("step", "observation", "reward", "done"))
    step = _step(obj)
    r = obj["reward"]
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r):
        raise MessageError("reward", f"expected a finite number, got {r!r}")
    if not isinstance(obj["done"], bool):
        raise MessageError("done", f"expected true or false, got {obj['done']!r}")
    leaves = obj["observation"]
    if leaves is None:
        return step, None, float(r), obj["done"]
    specs, treedef = jax.tree_util.tree_flatten(structure)
    if not isinstance(leaves, list) or len(leaves) != len(specs):
        raise MessageError("observation", f"expected a list of {len(specs)} leaf value(s) "
                                          f"(or null), got {leaves!r}")
    arrays = [_array(v, tuple(s.shape), s.dtype, f"observation[{i}]")
              for i, (v, s) in enumerate(zip(leaves, specs))]
    from pomdpjax.models.specs import Discrete

    if isinstance(spec, Discrete) and len(arrays) == 1 and not 0 <= int(arrays[0]) < spec.n:
        raise MessageError("observation[0]", f"expected an integer in [0, {spec.n}), got "
                                             f"{int(arrays[0])}")
    return step, jax.tree_util.tree_unflatten(treedef, arrays), float(r), obj["done"]


def encode_belief(step: int, action: Any, reward: float, total: float, summary: dict) -> str:
    """The belief message after the update of ``step``."""
    return json.dumps({"step": int(step), "action": np.asarray(action).tolist(),
                       "reward": float(reward), "return": float(total), "belief": summary})
